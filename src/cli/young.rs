//! `pumpbench young`: the static Young modulus from a table of (p, w0) measurements (paper §2);
//! the computation is [`pumpbench_analysis::young`], this file reads the flags and prints.

use anyhow::{bail, Context};
use pumpbench_analysis::young::{fit_young, parse_table};
use serde::Serialize;
use std::path::PathBuf;

/// Arguments of `pumpbench young`.
#[derive(Debug, clap::Args)]
pub struct YoungArgs {
    /// CSV table of measurements: header with `p_kpa` or `p_pa`, and `w0_um`, `w0_mm` or `w0_m`.
    #[arg(long, value_name = "FILE.csv")]
    pub table: PathBuf,
    /// Membrane radius R in mm, in (0, 100].
    #[arg(long, value_name = "MM")]
    pub radius_mm: f64,
    /// Membrane thickness h in µm, in (0, R].
    #[arg(long, value_name = "UM")]
    pub thickness_um: f64,
    /// Poisson ratio ν, in [0, 0.5).
    #[arg(long, default_value_t = 0.499, value_name = "NU")]
    pub poisson: f64,
    /// Print one JSON object instead of the readable summary.
    #[arg(long)]
    pub json: bool,
}

/// The `--json` output.
#[derive(Debug, Serialize)]
struct YoungJson {
    youngs_modulus_kpa: f64,
    youngs_modulus_stderr_kpa: f64,
    slope_um_per_kpa: f64,
    slope_stderr_um_per_kpa: f64,
    points: usize,
    r_squared: f64,
    intercept_um: Option<f64>,
    radius_mm: f64,
    thickness_um: f64,
    poisson_ratio: f64,
}

/// m/Pa → µm/kPa.
const UM_PER_KPA: f64 = 1e9;

fn check_range(field: &str, value: f64, ok: bool, allowed: &str) -> anyhow::Result<()> {
    if !ok {
        bail!("{field} = {value} is out of range: allowed {allowed}");
    }
    Ok(())
}

/// Runs `pumpbench young`.
pub fn run(args: YoungArgs) -> anyhow::Result<()> {
    let r = args.radius_mm;
    let h = args.thickness_um;
    let nu = args.poisson;
    crate::cli::usage::usage(
        check_range("--radius-mm", r, r > 0.0 && r <= 100.0, "(0, 100] mm")
            .and_then(|()| {
                check_range(
                    "--thickness-um",
                    h,
                    h > 0.0 && h <= r * 1e3,
                    "(0, radius] µm, i.e. at most --radius-mm × 1000",
                )
            })
            .and_then(|()| check_range("--poisson", nu, (0.0..0.5).contains(&nu), "[0, 0.5)"))
            .and_then(|()| {
                if args.table.is_file() {
                    Ok(())
                } else {
                    bail!("--table {}: no such file", args.table.display())
                }
            }),
    )?;

    let path = &args.table;
    let text = std::fs::read_to_string(path)
        .with_context(|| format!("cannot read the table {}", path.display()))?;
    let points = parse_table(&text).with_context(|| format!("in the table {}", path.display()))?;
    let fit = fit_young(&points, r * 1e-3, h * 1e-6, nu)
        .with_context(|| format!("cannot fit the table {}", path.display()))?;

    let out = YoungJson {
        youngs_modulus_kpa: fit.youngs_modulus_pa * 1e-3,
        youngs_modulus_stderr_kpa: fit.youngs_modulus_stderr_pa * 1e-3,
        slope_um_per_kpa: fit.slope_m_per_pa * UM_PER_KPA,
        slope_stderr_um_per_kpa: fit.slope_stderr_m_per_pa * UM_PER_KPA,
        points: fit.points,
        r_squared: fit.r_squared,
        intercept_um: fit.with_intercept.map(|f| f.intercept_m * 1e6),
        radius_mm: r,
        thickness_um: h,
        poisson_ratio: nu,
    };
    if args.json {
        outln!("{}", serde_json::to_string_pretty(&out)?);
        return Ok(());
    }
    outln!(
        "Young modulus (static, paper §2): E = {:.1} ± {:.1} kPa",
        out.youngs_modulus_kpa,
        out.youngs_modulus_stderr_kpa
    );
    outln!("  points: {}   R²: {:.5}", out.points, out.r_squared);
    outln!(
        "  slope w0/p (through the origin): {:.4} ± {:.4} µm/kPa",
        out.slope_um_per_kpa,
        out.slope_stderr_um_per_kpa
    );
    match fit.with_intercept {
        Some(c) => outln!(
            "  check, fit with intercept: slope {:.4} µm/kPa, intercept {:.3} µm",
            c.slope_m_per_pa * UM_PER_KPA,
            c.intercept_m * 1e6
        ),
        None => outln!("  check, fit with intercept: not possible (all pressures equal)"),
    }
    outln!("  R = {r} mm, h = {h} µm, ν = {nu}");
    Ok(())
}
