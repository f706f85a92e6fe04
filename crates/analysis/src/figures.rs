//! The figures a researcher compares with the paper:
//!
//! - [`draw_cycle`]: the measured cycle against the model's, folded over the steady whole
//!   cycles (mean ± one standard deviation across cycles), the steps marked and labelled,
//!   the line pressures and the residual;
//! - [`draw_qav`]: Q_av against f and against p0 from several recordings (balance ± its
//!   standard error) against the model's curves;
//! - [`draw_trend`]: Q_av per cycle, measured and modelled, and the balance's rolling slope
//!   against run time, the residual below ([`crate::trend`]).
//!
//! PNG or SVG by the file's extension; legends sit in a column right of the panels, outside
//! the data. Files are written under a temporary name and renamed into place.

use crate::fit::series::{cycle_period_s, Collector};
use plotters::{coord::Shift, prelude::*};
use pumpbench_host_core::core::{CoreConfig, CoreError, HostCore};
use pumpbench_model::pump::Pump;

use pumpbench_record::inputs::CoreInput;
use std::{
    ops::Range,
    path::{Path, PathBuf},
};

/// Image size, pixels (SVG user units).
pub const FIGURE_SIZE: (u32, u32) = (1400, 1000);
/// Phase bins per cycle of the folded cycle.
pub const PHASE_BINS: usize = 240;

/// A figure that could not be made.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum FigureError {
    /// Replaying the recording failed.
    #[error(transparent)]
    Core(#[from] CoreError),
    /// Reading the recording failed.
    #[error(transparent)]
    Load(#[from] pumpbench_record::inputs::LoadError),
    /// Not enough data.
    #[error("nothing to plot: {0}")]
    Empty(&'static str),
    /// Unknown extension.
    #[error("cannot plot to {}: the extension must be .png or .svg", .0.display())]
    Extension(PathBuf),
    /// The file exists.
    #[error("{} already exists (give --overwrite to replace it)", .0.display())]
    Exists(PathBuf),
    /// Drawing or writing failed.
    #[error("drawing {}: {message}", path.display())]
    Draw {
        /// The file.
        path: PathBuf,
        /// What plotters said.
        message: String,
    },
}

/// Mean and spread of one quantity per phase bin.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Band {
    /// Mean per bin (NaN: no sample).
    pub mean: Vec<f64>,
    /// Standard deviation across the samples of the bin (NaN below 2 samples).
    pub std: Vec<f64>,
}

/// One recording folded over its steady whole cycles.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct FoldedCycle {
    /// The cycle T, s.
    pub period_s: f64,
    /// Steps per cycle.
    pub steps: usize,
    /// The step table (V1, C, V2 high) for the labels.
    pub states: Vec<[bool; 3]>,
    /// Bin centres, s since the cycle's start.
    pub phase_s: Vec<f64>,
    /// Whole steady cycles folded.
    pub cycles: usize,
    /// Measured Q, µL/s.
    pub q_measured: Band,
    /// The model with the recording's nominal pump, µL/s.
    pub q_nominal: Band,
    /// The model with the fitted pump, when given, µL/s.
    pub q_fitted: Option<Band>,
    /// Measured line pressures V1, C, V2, kPa (NaN where no sensor).
    pub lines_measured: [Band; 3],
    /// Model line pressures, kPa (of the fitted model when given).
    pub lines_model: [Band; 3],
    /// Residual measured − model (fitted when given), µL/s.
    pub residual: Band,
}

struct Acc {
    sum: Vec<f64>,
    sq: Vec<f64>,
    n: Vec<u64>,
}

impl Acc {
    fn new(bins: usize) -> Self {
        Acc {
            sum: vec![0.0; bins],
            sq: vec![0.0; bins],
            n: vec![0; bins],
        }
    }
    fn push(&mut self, b: usize, v: f64) {
        if v.is_finite() {
            self.sum[b] += v;
            self.sq[b] += v * v;
            self.n[b] += 1;
        }
    }
    fn band(&self) -> Band {
        let mut out = Band::default();
        for b in 0..self.n.len() {
            let n = self.n[b] as f64;
            let m = self.sum[b] / n;
            out.mean.push(if n > 0.0 { m } else { f64::NAN });
            out.std.push(if n > 1.0 {
                ((self.sq[b] - n * m * m) / (n - 1.0)).max(0.0).sqrt()
            } else {
                f64::NAN
            });
        }
        out
    }
}

/// Replays the recording with `nominal` (and `fitted`, if given) and folds the steady whole
/// cycles (table cycle c spans [(c + 1)·T, (c + 2)·T) of run time).
pub fn fold_cycle(
    cfg: &CoreConfig,
    inputs: &[CoreInput],
    fitted: Option<&Pump>,
) -> Result<FoldedCycle, FigureError> {
    let mut it = inputs.iter().cloned().map(Ok::<_, FigureError>);
    fold_cycle_stream(cfg, &mut it, fitted)
}

/// One sample waiting for its cycle to be known whole.
struct Pending {
    cycle: i64,
    bin: usize,
    q_ul_s: f64,
    nominal_ul_s: f64,
    fitted_ul_s: f64,
    lines_model_kpa: Option<[f64; 3]>,
    lines_measured_kpa: Option<[f64; 3]>,
}

/// As [`fold_cycle`], over inputs as they come (a recording's stream): both cores are fed
/// each input in turn, the samples are folded as they come, and only the samples of the
/// cycle in progress wait (until a later sample shows that it is whole): memory does not
/// grow with the recording.
pub fn fold_cycle_stream<E>(
    cfg: &CoreConfig,
    inputs: &mut dyn Iterator<Item = Result<CoreInput, E>>,
    fitted: Option<&Pump>,
) -> Result<FoldedCycle, FigureError>
where
    FigureError: From<E>,
{
    let core_for = |pump: &Pump| -> Result<HostCore, CoreError> {
        let mut c = cfg.clone();
        c.pump = pump.clone();
        c.decimate = 1;
        HostCore::new(c)
    };
    let mut nominal = (core_for(&cfg.pump)?, Collector::collecting(true));
    let mut fit = match fitted {
        Some(p) => Some((core_for(p)?, Collector::collecting(true))),
        None => None,
    };
    let period = cycle_period_s(cfg);
    let first = f64::from(cfg.calibrator.first_steady_cycle);
    let bins = PHASE_BINS;
    let (mut qm, mut qn, mut qf, mut res) = (
        Acc::new(bins),
        Acc::new(bins),
        Acc::new(bins),
        Acc::new(bins),
    );
    let mut lm: [Acc; 3] = [Acc::new(bins), Acc::new(bins), Acc::new(bins)];
    let mut lmod: [Acc; 3] = [Acc::new(bins), Acc::new(bins), Acc::new(bins)];
    let mut cycles = std::collections::BTreeSet::new();
    let mut pending: std::collections::VecDeque<Pending> = std::collections::VecDeque::new();
    // The samples of each core, paired by their place (the cores emit one of each per
    // sample, in the same feed step).
    use std::collections::VecDeque;
    let (mut nq, mut nm, mut nl) = (VecDeque::new(), VecDeque::new(), VecDeque::new());
    let (mut fm, mut fl) = (VecDeque::new(), VecDeque::new());
    let has_fit = fit.is_some();
    let mut commit = |p: Pending, cycles: &mut std::collections::BTreeSet<i64>| {
        cycles.insert(p.cycle);
        let b = p.bin;
        qm.push(b, p.q_ul_s);
        qn.push(b, p.nominal_ul_s);
        qf.push(b, p.fitted_ul_s);
        res.push(
            b,
            p.q_ul_s
                - if has_fit {
                    p.fitted_ul_s
                } else {
                    p.nominal_ul_s
                },
        );
        if let Some(l) = p.lines_model_kpa {
            for (acc, v) in lmod.iter_mut().zip(l) {
                acc.push(b, v);
            }
        }
        if let Some(l) = p.lines_measured_kpa {
            for (acc, v) in lm.iter_mut().zip(l) {
                acc.push(b, v);
            }
        }
    };
    let mut i = 0usize;
    let mut done = false;
    while !done {
        match inputs.next() {
            Some(input) => {
                let input = input?;
                let what = |e: CoreError| CoreError::At {
                    input: pumpbench_record::inputs::describe(i, &input),
                    source: Box::new(e),
                };
                pumpbench_record::inputs::feed_one(&mut nominal.0, &input, &mut nominal.1)
                    .map_err(what)?;
                if let Some(f) = fit.as_mut() {
                    pumpbench_record::inputs::feed_one(&mut f.0, &input, &mut f.1).map_err(what)?;
                }
                i += 1;
            }
            None => done = true,
        }
        nq.extend(nominal.1.measured.drain(..));
        nm.extend(nominal.1.model.drain(..).map(|m| m.q_out_ul_s));
        nl.extend(nominal.1.lines.drain(..));
        if let Some(f) = fit.as_mut() {
            fm.extend(f.1.model.drain(..).map(|m| m.q_out_ul_s));
            fl.extend(f.1.lines.drain(..));
        }
        while !nq.is_empty() && (done || (!nm.is_empty() && (!has_fit || !fm.is_empty()))) {
            let Some(q) = nq.pop_front() else { break };
            let mn = nm.pop_front().unwrap_or(f64::NAN);
            let mf = if has_fit {
                fm.pop_front().unwrap_or(f64::NAN)
            } else {
                f64::NAN
            };
            let l_nominal = nl.pop_front();
            let l_fit = if has_fit { fl.pop_front() } else { None };
            // Every cycle that ends by this sample is whole.
            while pending
                .front()
                .is_some_and(|p| (p.cycle as f64 + 2.0) * period <= q.t_s)
            {
                if let Some(p) = pending.pop_front() {
                    commit(p, &mut cycles);
                }
            }
            let c = (q.t_s / period).floor() - 1.0;
            if c < first || !q.calibrated || !q.t_s.is_finite() {
                continue;
            }
            let phase = q.t_s - (c + 1.0) * period;
            let b = ((phase / period * bins as f64) as usize).min(bins - 1);
            let model_lines = if has_fit {
                l_fit.as_ref()
            } else {
                l_nominal.as_ref()
            };
            pending.push_back(Pending {
                cycle: c as i64,
                bin: b,
                q_ul_s: q.q_ul_s.unwrap_or(f64::NAN),
                nominal_ul_s: mn,
                fitted_ul_s: mf,
                lines_model_kpa: model_lines.map(|l| l.model_kpa),
                lines_measured_kpa: l_nominal
                    .as_ref()
                    .map(|l| l.measured_kpa.unwrap_or([f64::NAN; 3])),
            });
        }
    }
    if cycles.is_empty() {
        return Err(FigureError::Empty(
            "no calibrated samples in steady whole cycles",
        ));
    }
    let n = cfg.drive.sequence.len();
    Ok(FoldedCycle {
        period_s: period,
        steps: n,
        states: (0..n).map(|k| cfg.drive.sequence.states(k)).collect(),
        phase_s: (0..bins)
            .map(|b| (b as f64 + 0.5) / bins as f64 * period)
            .collect(),
        cycles: cycles.len(),
        q_measured: qm.band(),
        q_nominal: qn.band(),
        q_fitted: fit.as_ref().map(|_| qf.band()),
        lines_measured: [lm[0].band(), lm[1].band(), lm[2].band()],
        lines_model: [lmod[0].band(), lmod[1].band(), lmod[2].band()],
        residual: res.band(),
    })
}

/// One recording's point of the Q_av figure.
#[derive(Debug, Clone, PartialEq)]
pub struct QavPoint {
    /// The pump's name.
    pub pump: String,
    /// p0, kPa.
    pub p0_kpa: f64,
    /// f, Hz.
    pub freq_hz: f64,
    /// The balance's Q_av, µL/s.
    pub q_av_ul_s: f64,
    /// Its standard error, µL/s.
    pub stderr_ul_s: f64,
}

/// A model curve of the Q_av figure.
#[derive(Debug, Clone, PartialEq)]
pub struct QavCurve {
    /// The pump's name (the curve takes its colour).
    pub pump: String,
    /// Written at the curve's right end, e.g. "p0 = 30 kPa".
    pub tag: String,
    /// f (Hz) or p0 (kPa).
    pub x: Vec<f64>,
    /// Q_av, µL/s.
    pub q_av_ul_s: Vec<f64>,
}

const COLORS: [RGBColor; 8] = [
    RGBColor(31, 119, 180),
    RGBColor(214, 39, 40),
    RGBColor(44, 160, 44),
    RGBColor(255, 127, 14),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
    RGBColor(227, 119, 194),
    RGBColor(23, 190, 207),
];

fn range<'a>(values: impl Iterator<Item = &'a f64>, include_zero: bool) -> Range<f64> {
    let (mut lo, mut hi) = values
        .filter(|v| v.is_finite())
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), &v| {
            (lo.min(v), hi.max(v))
        });
    if lo > hi {
        return 0.0..1.0;
    }
    if include_zero {
        lo = lo.min(0.0);
        hi = hi.max(0.0);
    }
    let span = (hi - lo).max(1e-9 * hi.abs().max(1.0));
    lo - 0.06 * span..hi + 0.06 * span
}

/// As [`range`], but from the 1st to the 99th percentile of `values` widened by half their
/// spread (at least 50 values; fewer: all of them), so that a start-up transient (the
/// balance's first estimates) does not flatten the rest; what lies beyond is clipped.
fn robust_range(values: &[f64], include_zero: bool) -> Range<f64> {
    let mut v: Vec<f64> = values.iter().copied().filter(|x| x.is_finite()).collect();
    if v.len() < 50 {
        return range(v.iter(), include_zero);
    }
    v.sort_by(f64::total_cmp);
    let at = |q: f64| v[((v.len() - 1) as f64 * q).round() as usize];
    let (lo, hi) = (at(0.01), at(0.99));
    let pad = 0.5 * (hi - lo);
    range([lo - pad, hi + pad].iter(), include_zero)
}

/// Where to write: `path` checked, and a temporary name beside it with the same extension.
fn targets(path: &Path, overwrite: bool) -> Result<(bool, PathBuf), FigureError> {
    let ext = path
        .extension()
        .and_then(|e| e.to_str())
        .map(str::to_ascii_lowercase);
    let svg = match ext.as_deref() {
        Some("svg") => true,
        Some("png") => false,
        _ => return Err(FigureError::Extension(path.to_path_buf())),
    };
    if path.exists() && !overwrite {
        return Err(FigureError::Exists(path.to_path_buf()));
    }
    let name = path
        .file_name()
        .map_or_else(|| "figure".into(), |n| n.to_string_lossy().into_owned());
    let temp = path.with_file_name(format!(".{}.tmp.{name}", std::process::id()));
    Ok((svg, temp))
}

fn render(
    path: &Path,
    overwrite: bool,
    draw: impl Fn(&DrawingArea<SVGBackend, Shift>) -> Result<(), String>,
    draw_png: impl Fn(&DrawingArea<BitMapBackend, Shift>) -> Result<(), String>,
) -> Result<(), FigureError> {
    let (svg, temp) = targets(path, overwrite)?;
    let fail = |message: String| {
        let _ = std::fs::remove_file(&temp);
        FigureError::Draw {
            path: path.to_path_buf(),
            message,
        }
    };
    if svg {
        let root = SVGBackend::new(&temp, FIGURE_SIZE).into_drawing_area();
        draw(&root).map_err(fail)?;
        root.present().map_err(|e| fail(e.to_string()))?;
    } else {
        let root = BitMapBackend::new(&temp, FIGURE_SIZE).into_drawing_area();
        draw_png(&root).map_err(fail)?;
        root.present().map_err(|e| fail(e.to_string()))?;
    }
    std::fs::rename(&temp, path).map_err(|e| fail(e.to_string()))
}

/// A legend entry: a line (or a marker) and its text.
struct Entry {
    label: String,
    color: RGBColor,
    dashed: bool,
    band: bool,
    marker: bool,
}

fn legend<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    title: &str,
    entries: &[Entry],
) -> Result<(), String> {
    let e = |x: DrawingAreaErrorKind<DB::ErrorType>| x.to_string();
    area.draw(&Text::new(
        title.to_string(),
        (10, 10),
        ("sans-serif", 20).into_font().style(FontStyle::Bold),
    ))
    .map_err(e)?;
    for (i, en) in entries.iter().enumerate() {
        let y = 44 + 30 * i as i32;
        if en.band {
            area.draw(&Rectangle::new(
                [(10, y - 8), (50, y + 8)],
                en.color.mix(0.25).filled(),
            ))
            .map_err(e)?;
        }
        if en.marker {
            area.draw(&Circle::new((30, y), 5, en.color.filled()))
                .map_err(e)?;
        } else if en.dashed {
            for k in 0..4 {
                let x0 = 10 + 10 * k;
                area.draw(&PathElement::new(
                    vec![(x0, y), (x0 + 6, y)],
                    en.color.stroke_width(3),
                ))
                .map_err(e)?;
            }
        } else {
            area.draw(&PathElement::new(
                vec![(10, y), (50, y)],
                en.color.stroke_width(3),
            ))
            .map_err(e)?;
        }
        area.draw(&Text::new(
            en.label.clone(),
            (60, y - 9),
            ("sans-serif", 18),
        ))
        .map_err(e)?;
    }
    Ok(())
}

/// The runs of consecutive finite points of a curve (each drawn as its own line).
pub fn runs(x: &[f64], y: &[f64]) -> Vec<Vec<(f64, f64)>> {
    let mut out: Vec<Vec<(f64, f64)>> = Vec::new();
    let mut open = false;
    for (&a, &b) in x.iter().zip(y) {
        if a.is_finite() && b.is_finite() {
            if !open {
                out.push(Vec::new());
                open = true;
            }
            if let Some(r) = out.last_mut() {
                r.push((a, b));
            }
        } else {
            open = false;
        }
    }
    out
}

fn dashed(points: &[(f64, f64)], every: usize) -> Vec<Vec<(f64, f64)>> {
    points
        .chunks(every.max(2))
        .step_by(2)
        .map(|c| c.to_vec())
        .collect()
}

/// The step labels: which lines are high (+p0) from each step on.
fn step_label(k: usize, s: [bool; 3]) -> String {
    let names = ["V1", "C", "V2"];
    let up: Vec<&str> = names
        .iter()
        .zip(s)
        .filter(|(_, h)| *h)
        .map(|(n, _)| *n)
        .collect();
    format!(
        "{} {}",
        k + 1,
        if up.is_empty() {
            "-".to_string()
        } else {
            up.join("+")
        }
    )
}

#[allow(
    clippy::too_many_lines,
    reason = "longer than the workspace's limit; to be split"
)]
fn draw_cycle_on<DB: DrawingBackend>(
    root: &DrawingArea<DB, Shift>,
    title: &str,
    f: &FoldedCycle,
) -> Result<(), String> {
    let e = |x: DrawingAreaErrorKind<DB::ErrorType>| x.to_string();
    root.fill(&WHITE).map_err(e)?;
    let body = root.titled(title, ("sans-serif", 28)).map_err(e)?;
    let (w, _) = body.dim_in_pixel();
    let (plots, side) = body.split_horizontally(w - 300);
    let h = plots.dim_in_pixel().1;
    let (top, rest) = plots.split_vertically(h * 45 / 100);
    let (mid, bottom) = rest.split_vertically(h * 30 / 100);
    let x = 0.0..f.period_s;
    let bands_q: Vec<&Band> = std::iter::once(&f.q_measured)
        .chain(std::iter::once(&f.q_nominal))
        .chain(f.q_fitted.iter())
        .collect();
    let yq = range(
        bands_q
            .iter()
            .flat_map(|b| {
                b.mean
                    .iter()
                    .zip(&b.std)
                    .flat_map(|(m, s)| [m + s.max(0.0), m - s.max(0.0), *m])
                    .collect::<Vec<_>>()
            })
            .collect::<Vec<_>>()
            .iter(),
        false,
    );
    let step_s = f.period_s / f.steps.max(1) as f64;
    let black = RGBColor(0, 0, 0);
    let measured_c = COLORS[0];
    let nominal_c = RGBColor(110, 110, 110);
    let fitted_c = COLORS[1];
    let draw_panel = |area: &DrawingArea<DB, Shift>,
                      y: Range<f64>,
                      ydesc: &str,
                      xdesc: &str,
                      series: &[(&Band, RGBColor, bool, bool)],
                      labels: bool|
     -> Result<(), String> {
        let mut ch = ChartBuilder::on(area)
            .margin(10)
            .margin_top(if labels { 30 } else { 10 })
            .x_label_area_size(if xdesc.is_empty() { 30 } else { 50 })
            .y_label_area_size(90)
            .build_cartesian_2d(x.clone(), y.clone())
            .map_err(e)?;
        ch.configure_mesh()
            .disable_x_mesh()
            .y_desc(ydesc)
            .x_desc(xdesc)
            .label_style(("sans-serif", 16))
            .axis_desc_style(("sans-serif", 18))
            .draw()
            .map_err(e)?;
        for k in 0..=f.steps {
            let t = k as f64 * step_s;
            ch.draw_series(std::iter::once(PathElement::new(
                vec![(t, y.start), (t, y.end)],
                black.mix(0.3).stroke_width(1),
            )))
            .map_err(e)?;
        }
        for (band, color, dash, spread) in series {
            if *spread {
                let upper: Vec<(f64, f64)> = f
                    .phase_s
                    .iter()
                    .zip(band.mean.iter().zip(&band.std))
                    .filter(|(_, (m, s))| m.is_finite() && s.is_finite())
                    .map(|(t, (m, s))| (*t, m + s))
                    .collect();
                let lower: Vec<(f64, f64)> = f
                    .phase_s
                    .iter()
                    .zip(band.mean.iter().zip(&band.std))
                    .filter(|(_, (m, s))| m.is_finite() && s.is_finite())
                    .map(|(t, (m, s))| (*t, m - s))
                    .rev()
                    .collect();
                if upper.len() > 1 {
                    let poly: Vec<(f64, f64)> = upper.into_iter().chain(lower).collect();
                    ch.draw_series(std::iter::once(Polygon::new(
                        poly,
                        color.mix(0.22).filled(),
                    )))
                    .map_err(e)?;
                }
            }
            for run in runs(&f.phase_s, &band.mean) {
                if *dash {
                    for piece in dashed(&run, 4) {
                        ch.draw_series(LineSeries::new(piece, color.stroke_width(2)))
                            .map_err(e)?;
                    }
                } else {
                    ch.draw_series(LineSeries::new(run, color.stroke_width(2)))
                        .map_err(e)?;
                }
            }
        }
        if labels {
            for k in 0..f.steps {
                let t = (k as f64 + 0.5) * step_s;
                let (px, _) = ch.backend_coord(&(t, y.end));
                area.draw(&Text::new(
                    step_label(k, f.states[k]),
                    (px - area.get_base_pixel().0 - 28, 6),
                    ("sans-serif", 16),
                ))
                .map_err(e)?;
            }
        }
        Ok(())
    };
    let mut q_series: Vec<(&Band, RGBColor, bool, bool)> = vec![
        (&f.q_measured, measured_c, false, true),
        (&f.q_nominal, nominal_c, true, false),
    ];
    if let Some(b) = &f.q_fitted {
        q_series.push((b, fitted_c, false, false));
    }
    draw_panel(&top, yq, "Q (µL/s)", "", &q_series, true)?;
    let line_bands: Vec<&Band> = f
        .lines_measured
        .iter()
        .chain(f.lines_model.iter())
        .collect();
    let yl = range(
        line_bands
            .iter()
            .flat_map(|b| b.mean.iter())
            .collect::<Vec<_>>()
            .into_iter(),
        false,
    );
    let mut l_series = Vec::new();
    for k in 0..3 {
        l_series.push((&f.lines_model[k], COLORS[2 + k], true, false));
        l_series.push((&f.lines_measured[k], COLORS[2 + k], false, false));
    }
    draw_panel(&mid, yl, "line p (kPa)", "", &l_series, false)?;
    let yr = range(
        f.residual
            .mean
            .iter()
            .zip(&f.residual.std)
            .flat_map(|(m, s)| [m + s.max(0.0), m - s.max(0.0)])
            .collect::<Vec<_>>()
            .iter(),
        true,
    );
    draw_panel(
        &bottom,
        yr,
        "residual (µL/s)",
        "time in cycle (s)",
        &[(&f.residual, fitted_c, false, true)],
        false,
    )?;
    let mut entries = vec![
        Entry {
            label: format!("measured, mean ± SD ({} cycles)", f.cycles),
            color: measured_c,
            dashed: false,
            band: true,
            marker: false,
        },
        Entry {
            label: "model, nominal".into(),
            color: nominal_c,
            dashed: true,
            band: false,
            marker: false,
        },
    ];
    if f.q_fitted.is_some() {
        entries.push(Entry {
            label: "model, fitted".into(),
            color: fitted_c,
            dashed: false,
            band: false,
            marker: false,
        });
    }
    for (k, n) in ["V1", "C", "V2"].iter().enumerate() {
        entries.push(Entry {
            label: format!("p {n} measured"),
            color: COLORS[2 + k],
            dashed: false,
            band: false,
            marker: false,
        });
        entries.push(Entry {
            label: format!("p {n} model"),
            color: COLORS[2 + k],
            dashed: true,
            band: false,
            marker: false,
        });
    }
    entries.push(Entry {
        label: format!(
            "residual vs {} model, ± SD",
            if f.q_fitted.is_some() {
                "fitted"
            } else {
                "nominal"
            }
        ),
        color: fitted_c,
        dashed: false,
        band: true,
        marker: false,
    });
    entries.push(Entry {
        label: "steps: k, lines at +p0".into(),
        color: RGBColor(170, 170, 170),
        dashed: false,
        band: false,
        marker: false,
    });
    legend(&side, "Legend", &entries)
}

/// Draws the folded cycle to `path` (`.png` or `.svg`).
pub fn draw_cycle(
    path: &Path,
    title: &str,
    f: &FoldedCycle,
    overwrite: bool,
) -> Result<(), FigureError> {
    render(
        path,
        overwrite,
        |a| draw_cycle_on(a, title, f),
        |a| draw_cycle_on(a, title, f),
    )
}

fn draw_qav_on<DB: DrawingBackend>(
    root: &DrawingArea<DB, Shift>,
    title: &str,
    points: &[QavPoint],
    by_f: &[QavCurve],
    by_p0: &[QavCurve],
    model_label: &str,
) -> Result<(), String> {
    let e = |x: DrawingAreaErrorKind<DB::ErrorType>| x.to_string();
    root.fill(&WHITE).map_err(e)?;
    let body = root.titled(title, ("sans-serif", 28)).map_err(e)?;
    let (w, _) = body.dim_in_pixel();
    let (plots, side) = body.split_horizontally(w - 330);
    let (left, right) = plots.split_horizontally(plots.dim_in_pixel().0 / 2);
    let pumps: Vec<String> = {
        let mut v: Vec<String> = points.iter().map(|p| p.pump.clone()).collect();
        v.sort();
        v.dedup();
        v
    };
    let color_of =
        |pump: &str| COLORS[pumps.iter().position(|p| p == pump).unwrap_or(0) % COLORS.len()];
    let yq = range(
        points
            .iter()
            .flat_map(|p| [p.q_av_ul_s + p.stderr_ul_s, p.q_av_ul_s - p.stderr_ul_s])
            .chain(
                by_f.iter()
                    .chain(by_p0)
                    .flat_map(|c| c.q_av_ul_s.iter().copied()),
            )
            .collect::<Vec<_>>()
            .iter(),
        true,
    );
    for (area, curves, xdesc, is_f) in [
        (&left, by_f, "f (Hz)", true),
        (&right, by_p0, "p0 (kPa)", false),
    ] {
        let xv = |p: &QavPoint| if is_f { p.freq_hz } else { p.p0_kpa };
        let xr = range(
            points
                .iter()
                .map(xv)
                .chain(curves.iter().flat_map(|c| c.x.iter().copied()))
                .collect::<Vec<_>>()
                .iter(),
            true,
        );
        let mut ch = ChartBuilder::on(area)
            .margin(14)
            .x_label_area_size(50)
            .y_label_area_size(80)
            .build_cartesian_2d(xr, yq.clone())
            .map_err(e)?;
        ch.configure_mesh()
            .x_desc(xdesc)
            .y_desc("Q_av (µL/s)")
            .label_style(("sans-serif", 16))
            .axis_desc_style(("sans-serif", 18))
            .draw()
            .map_err(e)?;
        for c in curves.iter() {
            let color = color_of(&c.pump);
            for run in runs(&c.x, &c.q_av_ul_s) {
                if let Some(&(x, y)) = run.last() {
                    let (px, py) = ch.backend_coord(&(x, y));
                    let base = area.get_base_pixel();
                    area.draw(&Text::new(
                        c.tag.clone(),
                        (px - base.0 - 90, py - base.1 - 22),
                        ("sans-serif", 15).into_font().color(&color),
                    ))
                    .map_err(e)?;
                }
                ch.draw_series(LineSeries::new(run, color.stroke_width(2)))
                    .map_err(e)?;
            }
        }
        for p in points {
            let c = color_of(&p.pump);
            let x = xv(p);
            ch.draw_series(std::iter::once(PathElement::new(
                vec![
                    (x, p.q_av_ul_s - p.stderr_ul_s),
                    (x, p.q_av_ul_s + p.stderr_ul_s),
                ],
                c.stroke_width(2),
            )))
            .map_err(e)?;
            ch.draw_series(std::iter::once(Circle::new(
                (x, p.q_av_ul_s),
                6,
                c.filled(),
            )))
            .map_err(e)?;
        }
    }
    let mut entries = Vec::new();
    for p in &pumps {
        entries.push(Entry {
            label: format!("pump {p}: balance ± SE"),
            color: color_of(p),
            dashed: false,
            band: false,
            marker: true,
        });
        entries.push(Entry {
            label: format!("pump {p}: {model_label}"),
            color: color_of(p),
            dashed: false,
            band: false,
            marker: false,
        });
    }
    legend(&side, "Legend", &entries)
}

/// Draws Q_av against f (left) and p0 (right) to `path` (`.png` or `.svg`).
pub fn draw_qav(
    path: &Path,
    title: &str,
    points: &[QavPoint],
    by_f: &[QavCurve],
    by_p0: &[QavCurve],
    model_label: &str,
    overwrite: bool,
) -> Result<(), FigureError> {
    if points.is_empty() {
        return Err(FigureError::Empty("no recording with a Q_av"));
    }
    render(
        path,
        overwrite,
        |a| draw_qav_on(a, title, points, by_f, by_p0, model_label),
        |a| draw_qav_on(a, title, points, by_f, by_p0, model_label),
    )
}

/// The trend figure's data: the per-cycle points, the balance's rolling slope and the
/// residual's least-squares line.
#[derive(Debug, Clone, PartialEq)]
pub struct TrendFigure {
    /// Per-cycle points (run time s; NaN rows break the curves).
    pub cycles: Vec<crate::trend::CyclePoint>,
    /// The balance's rolling slope: (run time s, µL/s).
    pub balance_slope: Vec<(f64, f64)>,
    /// Its trailing window, s.
    pub window_s: f64,
    /// The residual's least-squares slope, µL/s per s (None: not determined).
    pub residual_slope_ul_s_per_s: Option<f64>,
    /// The residual line's value at `residual_mean_t_s`, µL/s.
    pub residual_mean_ul_s: f64,
    /// The mean run time of the residuals, s.
    pub residual_mean_t_s: f64,
}

fn draw_trend_on<DB: DrawingBackend>(
    root: &DrawingArea<DB, Shift>,
    title: &str,
    f: &TrendFigure,
) -> Result<(), String> {
    let e = |x: DrawingAreaErrorKind<DB::ErrorType>| x.to_string();
    root.fill(&WHITE).map_err(e)?;
    let body = root.titled(title, ("sans-serif", 28)).map_err(e)?;
    let (w, _) = body.dim_in_pixel();
    let (plots, side) = body.split_horizontally(w - 360);
    let h = plots.dim_in_pixel().1;
    let (top, bottom) = plots.split_vertically(h * 60 / 100);
    let times: Vec<f64> = f
        .cycles
        .iter()
        .map(|c| c.t_s)
        .chain(f.balance_slope.iter().map(|p| p.0))
        .filter(|t| t.is_finite())
        .collect();
    let t_max = times.iter().copied().fold(0.0, f64::max);
    let (unit, per) = crate::trend::time_unit(t_max);
    let x = range(
        times.iter().map(|t| t / per).collect::<Vec<_>>().iter(),
        true,
    );
    let xs = |t: f64| t / per;
    let measured_c = COLORS[0];
    let model_c = RGBColor(110, 110, 110);
    let running_c = COLORS[2];
    let slope_c = COLORS[3];
    let residual_c = COLORS[1];
    let col = |g: fn(&crate::trend::CyclePoint) -> f64| -> (Vec<f64>, Vec<f64>) {
        (
            f.cycles.iter().map(|c| xs(c.t_s)).collect(),
            f.cycles.iter().map(g).collect(),
        )
    };
    let q_values: Vec<f64> = f
        .cycles
        .iter()
        .flat_map(|c| [c.measured_ul_s, c.model_ul_s, c.balance_ul_s])
        .chain(f.balance_slope.iter().map(|p| p.1))
        .collect();
    let yq = robust_range(&q_values, false);
    let mut ch = ChartBuilder::on(&top)
        .margin(10)
        .x_label_area_size(30)
        .y_label_area_size(90)
        .build_cartesian_2d(x.clone(), yq)
        .map_err(e)?;
    ch.configure_mesh()
        .y_desc("Q_av (µL/s)")
        .label_style(("sans-serif", 16))
        .axis_desc_style(("sans-serif", 18))
        .draw()
        .map_err(e)?;
    let (cx, cq) = col(|c| c.measured_ul_s);
    for run in runs(&cx, &cq) {
        ch.draw_series(LineSeries::new(run, measured_c.stroke_width(2)))
            .map_err(e)?;
    }
    let bx: Vec<f64> = f.balance_slope.iter().map(|p| xs(p.0)).collect();
    let by: Vec<f64> = f.balance_slope.iter().map(|p| p.1).collect();
    for run in runs(&bx, &by) {
        ch.draw_series(LineSeries::new(run, slope_c.stroke_width(2)))
            .map_err(e)?;
    }
    let (_, cb) = col(|c| c.balance_ul_s);
    for run in runs(&cx, &cb) {
        ch.draw_series(LineSeries::new(run, running_c.stroke_width(2)))
            .map_err(e)?;
    }
    let (_, cm) = col(|c| c.model_ul_s);
    for run in runs(&cx, &cm) {
        for piece in dashed(&run, 6.max(run.len() / 60)) {
            ch.draw_series(LineSeries::new(piece, model_c.stroke_width(3)))
                .map_err(e)?;
        }
    }
    let (_, cr) = col(|c| c.residual_ul_s);
    let mut yr_values = cr.clone();
    if let Some(s) = f.residual_slope_ul_s_per_s {
        for t in [x.start * per, x.end * per] {
            yr_values.push(f.residual_mean_ul_s + s * (t - f.residual_mean_t_s));
        }
    }
    let yr = robust_range(&yr_values, true);
    let mut ch = ChartBuilder::on(&bottom)
        .margin(10)
        .x_label_area_size(50)
        .y_label_area_size(90)
        .build_cartesian_2d(x.clone(), yr)
        .map_err(e)?;
    ch.configure_mesh()
        .y_desc("residual (µL/s)")
        .x_desc(format!("run time ({unit})"))
        .label_style(("sans-serif", 16))
        .axis_desc_style(("sans-serif", 18))
        .draw()
        .map_err(e)?;
    ch.draw_series(std::iter::once(PathElement::new(
        vec![(x.start, 0.0), (x.end, 0.0)],
        RGBColor(0, 0, 0).mix(0.4).stroke_width(1),
    )))
    .map_err(e)?;
    for run in runs(&cx, &cr) {
        ch.draw_series(LineSeries::new(run, residual_c.stroke_width(2)))
            .map_err(e)?;
    }
    if let Some(s) = f.residual_slope_ul_s_per_s {
        let line: Vec<(f64, f64)> = (0..=160)
            .map(|k| {
                let xv = x.start + (x.end - x.start) * f64::from(k) / 160.0;
                (
                    xv,
                    f.residual_mean_ul_s + s * (xv * per - f.residual_mean_t_s),
                )
            })
            .collect();
        for piece in dashed(&line, 4) {
            ch.draw_series(LineSeries::new(piece, RGBColor(0, 0, 0).stroke_width(2)))
                .map_err(e)?;
        }
    }
    let line = |label: String, color: RGBColor, dashed: bool| Entry {
        label,
        color,
        dashed,
        band: false,
        marker: false,
    };
    let mut entries = vec![
        line("Q_av measured (per cycle, ΔP)".into(), measured_c, false),
        line("Q_av model (per cycle)".into(), model_c, true),
        line("Q_av balance, fit so far".into(), running_c, false),
        line(
            format!("balance slope, last {:.0} s", f.window_s),
            slope_c,
            false,
        ),
        line("residual measured − model".into(), residual_c, false),
    ];
    if let Some(s) = f.residual_slope_ul_s_per_s {
        entries.push(line(
            format!("residual trend {:+.2e} µL/s per h", s * 3600.0),
            RGBColor(0, 0, 0),
            true,
        ));
    }
    legend(&side, "Legend", &entries)
}

/// Draws the trend figure (Q_av per cycle, measured and modelled, the balance's rolling
/// slope; the residual below) to `path` (`.png` or `.svg`).
pub fn draw_trend(
    path: &Path,
    title: &str,
    f: &TrendFigure,
    overwrite: bool,
) -> Result<(), FigureError> {
    if f.cycles.is_empty() && f.balance_slope.is_empty() {
        return Err(FigureError::Empty(
            "no completed steady cycle and no balance slope",
        ));
    }
    render(
        path,
        overwrite,
        |a| draw_trend_on(a, title, f),
        |a| draw_trend_on(a, title, f),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bands_are_mean_and_sample_deviation_per_bin() {
        let mut a = Acc::new(2);
        for v in [1.0, 2.0, 3.0, f64::NAN] {
            a.push(0, v);
        }
        a.push(1, 5.0);
        let b = a.band();
        assert_eq!(b.mean, vec![2.0, 5.0]);
        assert!((b.std[0] - 1.0).abs() < 1e-12);
        assert!(b.std[1].is_nan());
        assert_eq!(step_label(0, [true, false, true]), "1 V1+V2");
        assert_eq!(step_label(5, [false; 3]), "6 -");
    }
}
