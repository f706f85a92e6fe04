//! `model --plot`: the model's pressures acting on the membranes p(t) on top (after the
//! valve clamp; not the line pressures `run --plot` draws), flows Q(t) below, sharing the
//! time axis.
//!
//! The format follows the file's extension: `.svg` (vector) or `.png` (1200×800 bitmap).
//! Text is rendered with the system's fonts through fontconfig/FreeType (plotters' `ttf`
//! feature), so a machine needs at least one font installed (Debian: `fonts-dejavu-core`).

use anyhow::{anyhow, bail, Context};
use plotters::{coord::Shift, prelude::*};
use pumpbench_analysis::figures::{axis_labels, runs};
use std::{ops::Range, path::Path};

/// Size of the image in pixels (SVG user units for `.svg`).
pub const PLOT_SIZE: (u32, u32) = (1200, 800);

/// The extensions [`write_plot`] accepts.
pub const PLOT_EXTENSIONS: [&str; 2] = ["svg", "png"];

/// Refuses an image path whose extension is not one the plots write (a usage error,
/// before any work).
pub fn check_extension(flag: &str, path: &std::path::Path) -> anyhow::Result<()> {
    let ok = path
        .extension()
        .and_then(|e| e.to_str())
        .map(str::to_ascii_lowercase)
        .is_some_and(|e| PLOT_EXTENSIONS.contains(&e.as_str()));
    if !ok {
        anyhow::bail!(
            "{flag} {}: the image format follows the extension; allowed .svg or .png",
            path.display()
        );
    }
    Ok(())
}

/// What [`write_plot`] draws. Every series has one value per entry of `t_s`; a non-finite
/// value breaks its curve (a gap in the data, or a flow not calibrated yet).
pub struct PlotData<'a> {
    /// Time of each sample, in s.
    pub t_s: &'a [f64],
    /// Line pressures in kPa, in the order V1, C, V2.
    pub pressures_kpa: [&'a [f64]; 3],
    /// Named flow curves in µL/s, e.g. `("Q_out", ..)`, `("Q_in", ..)`, `("Q_c", ..)`.
    pub flows_ul_s: Vec<(&'a str, &'a [f64])>,
}

/// Names of the three pressure lines, in the order of [`PlotData::pressures_kpa`].
const LINE_NAMES: [&str; 3] = ["V1", "C", "V2"];
const LINE_COLORS: [RGBColor; 3] = [
    RGBColor(31, 119, 180),
    RGBColor(214, 39, 40),
    RGBColor(44, 160, 44),
];
const FLOW_COLORS: [RGBColor; 6] = [
    RGBColor(0, 0, 0),
    RGBColor(255, 127, 14),
    RGBColor(148, 103, 189),
    RGBColor(23, 190, 207),
    RGBColor(140, 86, 75),
    RGBColor(227, 119, 194),
];

/// Writes a two-panel plot of `series` to `path` (`.svg` or `.png`, by extension), under a
/// temporary name in the same folder renamed into place when complete.
pub fn write_plot(path: &Path, title: &str, series: &PlotData) -> anyhow::Result<()> {
    let ext = path
        .extension()
        .and_then(|e| e.to_str())
        .map(str::to_ascii_lowercase)
        .filter(|e| PLOT_EXTENSIONS.contains(&e.as_str()));
    let Some(ext) = ext else {
        // The error names the allowed extensions.
        return write_plot_at(path, title, series);
    };
    check(series)?;
    // The extension stays last: it chooses the image format.
    let temp =
        pumpbench_record::output::temp_beside(&path.with_extension(""), &format!("tmp.{ext}"));
    match write_plot_at(&temp, title, series) {
        Ok(()) => {
            std::fs::rename(&temp, path).with_context(|| format!("cannot write {}", path.display()))
        }
        Err(e) => {
            let _ = std::fs::remove_file(&temp);
            Err(e)
        }
    }
}

fn write_plot_at(path: &Path, title: &str, series: &PlotData) -> anyhow::Result<()> {
    let ext = path
        .extension()
        .and_then(|e| e.to_str())
        .map(str::to_ascii_lowercase);
    // Check the data before creating the file.
    check(series)?;
    match ext.as_deref() {
        Some("svg") => {
            let root = SVGBackend::new(path, PLOT_SIZE).into_drawing_area();
            draw(&root, title, series)?;
            root.present()
                .map_err(|e| anyhow!("{e}"))
                .with_context(|| format!("cannot write {}", path.display()))?;
        }
        Some("png") => {
            let root = BitMapBackend::new(path, PLOT_SIZE).into_drawing_area();
            draw(&root, title, series)?;
            root.present()
                .map_err(|e| anyhow!("{e}"))
                .with_context(|| format!("cannot write {}", path.display()))?;
        }
        _ => bail!(
            "cannot plot to {}: the extension must be one of {}",
            path.display(),
            PLOT_EXTENSIONS
                .iter()
                .map(|e| format!(".{e}"))
                .collect::<Vec<_>>()
                .join(", ")
        ),
    }
    Ok(())
}

fn check(series: &PlotData) -> anyhow::Result<()> {
    let n = series.t_s.len();
    if n == 0 {
        bail!("nothing to plot: no time samples");
    }
    let named = LINE_NAMES
        .iter()
        .zip(series.pressures_kpa.iter())
        .map(|(name, s)| (*name, *s))
        .chain(series.flows_ul_s.iter().copied());
    for (name, s) in named {
        if s.len() != n {
            bail!(
                "series {name} has {} values but there are {n} time samples",
                s.len()
            );
        }
    }
    Ok(())
}

/// The finite range of `values`, padded by 5 % (or ±1 when it is a single value).
fn padded_range<'a>(values: impl Iterator<Item = &'a f64>) -> Range<f64> {
    let (lo, hi) = values
        .filter(|v| v.is_finite())
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), &v| {
            (lo.min(v), hi.max(v))
        });
    if lo > hi {
        return -1.0..1.0;
    }
    let span = hi - lo;
    if span <= f64::EPSILON * lo.abs().max(hi.abs()) {
        let pad = if lo == 0.0 { 1.0 } else { 0.1 * lo.abs() };
        return lo - pad..hi + pad;
    }
    lo - 0.05 * span..hi + 0.05 * span
}

fn draw<DB: DrawingBackend>(
    root: &DrawingArea<DB, Shift>,
    title: &str,
    series: &PlotData,
) -> anyhow::Result<()> {
    let err = |what: &'static str| {
        move |e: DrawingAreaErrorKind<DB::ErrorType>| anyhow!("cannot draw {what}: {e}")
    };
    root.fill(&WHITE).map_err(err("the background"))?;
    let body = root
        .titled(title, ("sans-serif", 30))
        .map_err(err("the title"))?;
    let (top, bottom) = body.split_vertically(body.dim_in_pixel().1 / 2);

    let x_range = padded_range(series.t_s.iter());
    // Keep the time axis tight: no padding beyond the data unless it is a single instant.
    let x_range = match (
        series
            .t_s
            .iter()
            .copied()
            .filter(|t| t.is_finite())
            .reduce(f64::min),
        series
            .t_s
            .iter()
            .copied()
            .filter(|t| t.is_finite())
            .reduce(f64::max),
    ) {
        (Some(lo), Some(hi)) if hi > lo => lo..hi,
        _ => x_range,
    };

    // Top: pressures.
    let p_range = padded_range(series.pressures_kpa.iter().flat_map(|s| s.iter()));
    let (fx, fp) = (axis_labels(&x_range), axis_labels(&p_range));
    // The time axis is shared: its name is written under the bottom panel only.
    let mut chart = ChartBuilder::on(&top)
        .margin(12)
        .margin_right(30)
        .x_label_area_size(35)
        .y_label_area_size(80)
        .build_cartesian_2d(x_range.clone(), p_range)
        .map_err(err("the pressure panel"))?;
    chart
        .configure_mesh()
        .y_desc("p on membrane (kPa)")
        .x_label_formatter(&fx)
        .y_label_formatter(&fp)
        .label_style(("sans-serif", 18))
        .axis_desc_style(("sans-serif", 20))
        .draw()
        .map_err(err("the pressure axes"))?;
    for ((name, s), color) in LINE_NAMES
        .iter()
        .zip(series.pressures_kpa.iter())
        .zip(LINE_COLORS)
    {
        for run in runs(series.t_s, s) {
            chart
                .draw_series(LineSeries::new(run, color.stroke_width(2)))
                .map_err(err("a pressure curve"))?;
        }
        chart
            .draw_series(LineSeries::new(std::iter::empty(), color.stroke_width(2)))
            .map_err(err("a pressure curve"))?
            .label(format!("p on membrane {name}"))
            .legend(move |(x, y)| {
                PathElement::new(vec![(x, y), (x + 24, y)], color.stroke_width(2))
            });
    }
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::UpperRight)
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .label_font(("sans-serif", 18))
        .draw()
        .map_err(err("the pressure legend"))?;

    // Bottom: flows.
    let q_range = padded_range(series.flows_ul_s.iter().flat_map(|(_, s)| s.iter()));
    let fq = axis_labels(&q_range);
    let mut chart = ChartBuilder::on(&bottom)
        .margin(12)
        .margin_right(30)
        .x_label_area_size(50)
        .y_label_area_size(80)
        .build_cartesian_2d(x_range, q_range)
        .map_err(err("the flow panel"))?;
    chart
        .configure_mesh()
        .x_desc("t (s)")
        .y_desc("Q (µL/s)")
        .x_label_formatter(&fx)
        .y_label_formatter(&fq)
        .label_style(("sans-serif", 18))
        .axis_desc_style(("sans-serif", 20))
        .draw()
        .map_err(err("the flow axes"))?;
    for (i, (name, s)) in series.flows_ul_s.iter().enumerate() {
        let color = FLOW_COLORS[i % FLOW_COLORS.len()];
        for run in runs(series.t_s, s) {
            chart
                .draw_series(LineSeries::new(run, color.stroke_width(2)))
                .map_err(err("a flow curve"))?;
        }
        chart
            .draw_series(LineSeries::new(std::iter::empty(), color.stroke_width(2)))
            .map_err(err("a flow curve"))?
            .label(*name)
            .legend(move |(x, y)| {
                PathElement::new(vec![(x, y), (x + 24, y)], color.stroke_width(2))
            });
    }
    if !series.flows_ul_s.is_empty() {
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::UpperRight)
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK)
            .label_font(("sans-serif", 18))
            .draw()
            .map_err(err("the flow legend"))?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::path::PathBuf;

    #[test]
    fn curves_break_at_non_finite_values() {
        let t = [0.0, 1.0, 2.0, 3.0, 4.0, 5.0];
        let y = [1.0, 2.0, f64::NAN, 3.0, f64::INFINITY, 4.0];
        let r = runs(&t, &y);
        assert_eq!(
            r,
            vec![
                vec![(0.0, 1.0), (1.0, 2.0)],
                vec![(3.0, 3.0)],
                vec![(5.0, 4.0)]
            ]
        );
        assert!(runs(&t, &[f64::NAN; 6]).is_empty());
    }

    struct Curves {
        t: Vec<f64>,
        p: [Vec<f64>; 3],
        q: [Vec<f64>; 3],
    }

    /// Made-up data: three square-ish pressure waves and three flow curves.
    fn curves() -> Curves {
        let f = 1.0;
        let t: Vec<f64> = (0..=1200).map(|i| f64::from(i) * 0.005).collect();
        let wave = |phase: f64| -> Vec<f64> {
            t.iter()
                .map(|&t| {
                    20.0 * (5.0 * (2.0 * std::f64::consts::PI * (f * t / 3.0 + phase)).sin()).tanh()
                })
                .collect()
        };
        let p = [wave(0.0), wave(1.0 / 3.0), wave(2.0 / 3.0)];
        let flow = |a: f64, phase: f64| -> Vec<f64> {
            t.iter()
                .map(|&t| a * (-((t + phase) % 1.0 - 0.2).powi(2) / 0.005).exp())
                .collect()
        };
        let q = [flow(0.05, 0.0), flow(-0.03, 0.5), flow(0.02, 0.25)];
        Curves { t, p, q }
    }

    fn data(c: &Curves) -> PlotData<'_> {
        PlotData {
            t_s: &c.t,
            pressures_kpa: [&c.p[0], &c.p[1], &c.p[2]],
            flows_ul_s: vec![("Q_out", &c.q[0]), ("Q_in", &c.q[1]), ("Q_c", &c.q[2])],
        }
    }

    fn temp_dir(tag: &str) -> PathBuf {
        let nanos = pumpbench_host_core::Nanos::now_unix().0;
        let dir = std::env::temp_dir().join(format!(
            "pumpbench-plot-{tag}-{}-{nanos}",
            std::process::id()
        ));
        std::fs::create_dir_all(&dir).expect("temp dir");
        dir
    }

    #[test]
    fn writes_svg_and_png() {
        let c = curves();
        let dir = temp_dir("ok");
        let svg = dir.join("run.svg");
        let png = dir.join("run.PNG");
        write_plot(&svg, "pump III, p0 = 20 kPa, f = 1 Hz", &data(&c)).expect("svg");
        write_plot(&png, "pump III, p0 = 20 kPa, f = 1 Hz", &data(&c)).expect("png");
        for p in [&svg, &png] {
            let len = std::fs::metadata(p).expect("file exists").len();
            assert!(len > 1000, "{} is only {len} bytes", p.display());
        }
        let text = std::fs::read_to_string(&svg).expect("svg text");
        assert!(
            !text.contains(">-0<") && !text.contains(">-0.0<"),
            "a -0 tick"
        );
        assert!(!text.contains("p_V1"), "the label of run's line pressure");
        for label in [
            "t (s)",
            "p on membrane (kPa)",
            "Q (µL/s)",
            "Q_out",
            "p on membrane V1",
            "pump III",
        ] {
            assert!(text.contains(label), "SVG lacks {label:?}");
        }
        let bytes = std::fs::read(&png).expect("png bytes");
        assert_eq!(&bytes[1..4], b"PNG");
        if std::env::var_os("PUMPBENCH_KEEP_PLOTS").is_none() {
            let _ = std::fs::remove_dir_all(&dir);
        }
    }

    #[test]
    fn refuses_other_extensions_and_bad_lengths() {
        let c = curves();
        let dir = temp_dir("bad");
        for name in ["run.pdf", "run"] {
            let e = write_plot(&dir.join(name), "x", &data(&c)).unwrap_err();
            let msg = e.to_string();
            assert!(msg.contains(".svg") && msg.contains(".png"), "{msg}");
            assert!(!dir.join(name).exists());
        }
        let short = [1.0, 2.0];
        let mut d = data(&c);
        d.flows_ul_s.push(("Q_bad", &short));
        let e = write_plot(&dir.join("run.svg"), "x", &d).unwrap_err();
        assert!(e.to_string().contains("Q_bad"), "{e}");
        let empty = PlotData {
            t_s: &[],
            pressures_kpa: [&[], &[], &[]],
            flows_ul_s: vec![],
        };
        assert!(write_plot(&dir.join("run.svg"), "x", &empty).is_err());
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn constant_and_non_finite_data_still_plot() {
        let t = [0.0, 1.0, 2.0];
        let z = [0.0, 0.0, 0.0];
        let q = [1.0, f64::NAN, 1.0];
        let d = PlotData {
            t_s: &t,
            pressures_kpa: [&z, &z, &z],
            flows_ul_s: vec![("Q_out", &q)],
        };
        let dir = temp_dir("flat");
        write_plot(&dir.join("flat.svg"), "flat", &d).expect("svg");
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn padded_ranges() {
        assert_eq!(padded_range([].iter()), -1.0..1.0);
        assert_eq!(padded_range([0.0, 0.0].iter()), -1.0..1.0);
        let r = padded_range([0.0, 10.0, f64::NAN].iter());
        assert!((r.start + 0.5).abs() < 1e-12 && (r.end - 10.5).abs() < 1e-12);
        let r = padded_range([5.0].iter());
        assert!(r.start < 5.0 && r.end > 5.0);
    }
}
