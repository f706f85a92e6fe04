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
    /// The whole run's calibrated measured Q, peak and trough per cycle (per a few cycles
    /// on long runs), µL/s.
    pub envelope_measured: crate::run_figure::Envelope,
    /// The whole run's model Q (fitted when given), likewise, µL/s.
    pub envelope_model: crate::run_figure::Envelope,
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
    // Bins of whole cycles: the peak and trough of each (of a few on long runs).
    let mut env_measured =
        crate::run_figure::Envelope::new(crate::run_figure::ENVELOPE_BINS, period);
    let mut env_model = env_measured.clone();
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
            if q.calibrated {
                env_measured.push(q.t_s, q.q_ul_s.unwrap_or(f64::NAN));
            }
            env_model.push(q.t_s, if has_fit { mf } else { mn });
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
        envelope_measured: env_measured,
        envelope_model: env_model,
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

pub(crate) const COLORS: [RGBColor; 8] = [
    RGBColor(31, 119, 180),
    RGBColor(214, 39, 40),
    RGBColor(44, 160, 44),
    RGBColor(255, 127, 14),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
    RGBColor(227, 119, 194),
    RGBColor(23, 190, 207),
];

pub(crate) fn range<'a>(values: impl Iterator<Item = &'a f64>, include_zero: bool) -> Range<f64> {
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
pub(crate) fn robust_range(values: &[f64], include_zero: bool) -> Range<f64> {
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

pub(crate) fn render(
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
pub(crate) struct Entry {
    pub(crate) label: String,
    pub(crate) color: RGBColor,
    pub(crate) band: bool,
    pub(crate) marker: bool,
}

pub(crate) fn legend<DB: DrawingBackend>(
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

/// A tick label with `decimals` decimals and never a negative zero (`-0.0` is `0.0`).
pub fn tick_label(v: f64, decimals: usize) -> String {
    let s = format!("{v:.decimals$}");
    match s.strip_prefix('-') {
        Some(rest) if rest.chars().all(|c| c == '0' || c == '.') => rest.to_string(),
        _ => s,
    }
}

/// The decimals an axis over `r` needs for ticks about a tenth of its span apart.
pub fn axis_decimals(r: &Range<f64>) -> usize {
    let span = (r.end - r.start).abs();
    if !(span.is_finite() && span > 0.0) {
        return 1;
    }
    (-(span / 10.0).log10()).ceil().clamp(0.0, 6.0) as usize
}

/// The tick formatter of an axis over `r` ([`tick_label`] with [`axis_decimals`]).
pub fn axis_labels(r: &Range<f64>) -> impl Fn(&f64) -> String {
    let d = axis_decimals(r);
    move |v: &f64| tick_label(*v, d)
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

/// The legend of the cycle figure: only what [`draw_cycle`] draws of `f` (label, colour,
/// drawn as a band).
pub fn cycle_legend(f: &FoldedCycle) -> Vec<(String, RGBColor, bool)> {
    let drawn = |b: &Band| b.mean.iter().any(|v| v.is_finite());
    let mut out = Vec::new();
    if drawn(&f.q_measured) {
        out.push((
            format!("Q measured ± SD ({} cycles)", f.cycles),
            CYCLE_MEASURED,
            true,
        ));
    }
    if drawn(&f.q_nominal) {
        out.push(("Q model, nominal".into(), CYCLE_NOMINAL, false));
    }
    if f.q_fitted.as_ref().is_some_and(drawn) {
        out.push(("Q model, fitted".into(), CYCLE_FITTED, false));
    }
    for (k, n) in ["V1", "C", "V2"].iter().enumerate() {
        if drawn(&f.lines_measured[k]) {
            out.push((format!("line {n} p, measured"), COLORS[2 + k], false));
        }
        if drawn(&f.lines_model[k]) {
            out.push((format!("line {n} p, model"), LINE_MODEL[k], false));
        }
    }
    if drawn(&f.residual) {
        out.push((
            format!(
                "residual vs {} model, ± SD",
                if f.q_fitted.is_some() {
                    "fitted"
                } else {
                    "nominal"
                }
            ),
            CYCLE_RESIDUAL,
            true,
        ));
    }
    out.push((
        "steps: k, lines at +p0".into(),
        RGBColor(170, 170, 170),
        false,
    ));
    if !f.envelope_measured.points().is_empty() {
        out.push((
            "whole run: measured peak/trough".into(),
            CYCLE_MEASURED,
            false,
        ));
    }
    if !f.envelope_model.points().is_empty() {
        out.push(("whole run: model peak/trough".into(), CYCLE_NOMINAL, false));
    }
    out
}

const CYCLE_MEASURED: RGBColor = COLORS[0];
const CYCLE_NOMINAL: RGBColor = RGBColor(255, 127, 14);
const CYCLE_FITTED: RGBColor = RGBColor(148, 103, 189);
const CYCLE_RESIDUAL: RGBColor = COLORS[1];
/// The model's line pressures: lighter tints of the measured lines' colours.
const LINE_MODEL: [RGBColor; 3] = [
    RGBColor(161, 217, 155),
    RGBColor(253, 190, 133),
    RGBColor(203, 183, 227),
];

fn draw_cycle_on<DB: DrawingBackend>(
    root: &DrawingArea<DB, Shift>,
    title: &str,
    f: &FoldedCycle,
) -> Result<(), String> {
    let e = |x: DrawingAreaErrorKind<DB::ErrorType>| x.to_string();
    root.fill(&WHITE).map_err(e)?;
    let body = root.titled(title, ("sans-serif", 26)).map_err(e)?;
    let (w, _) = body.dim_in_pixel();
    let (plots, side) = body.split_horizontally(w - 330);
    let h = plots.dim_in_pixel().1;
    let drawn = |b: &Band| b.mean.iter().any(|v| v.is_finite());
    let has_lines = f.lines_measured.iter().chain(&f.lines_model).any(drawn);
    let has_whole = !f.envelope_measured.points().is_empty();
    // The panels' shares of the height (no panel for what is not there).
    let (sq, sl, sr) = match (has_lines, has_whole) {
        (true, true) => (34, 22, 18),
        (true, false) => (45, 30, 25),
        (false, true) => (45, 0, 25),
        (false, false) => (65, 0, 35),
    };
    let (top, rest) = plots.split_vertically(h * sq / 100);
    let (mid, rest) = rest.split_vertically(h * sl / 100);
    let (bottom, whole) = if has_whole {
        rest.split_vertically(h * sr / 100)
    } else {
        let (a, b) = rest.split_vertically(rest.dim_in_pixel().1);
        (a, b)
    };
    let x = 0.0..f.period_s;
    let fx = axis_labels(&x);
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
    // (band, colour, stroke width, spread drawn): models first and wider, so that the
    // measured curve drawn after them stays visible.
    let draw_panel = |area: &DrawingArea<DB, Shift>,
                      y: Range<f64>,
                      ydesc: &str,
                      xdesc: &str,
                      series: &[(&Band, RGBColor, u32, bool)],
                      labels: bool|
     -> Result<(), String> {
        let fy = axis_labels(&y);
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
            .x_label_formatter(&fx)
            .y_label_formatter(&fy)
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
        for (band, color, width, spread) in series {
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
                ch.draw_series(LineSeries::new(run, color.stroke_width(*width)))
                    .map_err(e)?;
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
    let mut q_series: Vec<(&Band, RGBColor, u32, bool)> =
        vec![(&f.q_nominal, CYCLE_NOMINAL, 4, false)];
    if let Some(b) = &f.q_fitted {
        q_series.push((b, CYCLE_FITTED, 4, false));
    }
    q_series.push((&f.q_measured, CYCLE_MEASURED, 2, true));
    draw_panel(&top, yq, "Q (µL/s)", "", &q_series, true)?;
    if has_lines {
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
        for (band, color) in f.lines_model.iter().zip(LINE_MODEL) {
            l_series.push((band, color, 5, false));
        }
        for (band, color) in f.lines_measured.iter().zip(&COLORS[2..]) {
            l_series.push((band, *color, 2, false));
        }
        draw_panel(&mid, yl, "line p (kPa)", "", &l_series, false)?;
    }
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
        &[(&f.residual, CYCLE_RESIDUAL, 2, true)],
        false,
    )?;
    if has_whole {
        draw_whole_run(&whole, &f.envelope_measured, &f.envelope_model, f.period_s)?;
    }
    let entries: Vec<Entry> = cycle_legend(f)
        .into_iter()
        .map(|(label, color, band)| Entry {
            label,
            color,
            band,
            marker: false,
        })
        .collect();
    legend(&side, "Legend", &entries)
}

/// The whole run's Q(t) as an envelope: measured min–max per bin filled, the model's as
/// its two edges.
pub(crate) fn draw_whole_run<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    measured: &crate::run_figure::Envelope,
    model: &crate::run_figure::Envelope,
    period_s: f64,
) -> Result<(), String> {
    let e = |x: DrawingAreaErrorKind<DB::ErrorType>| x.to_string();
    let env_m = measured.points();
    let env_o = model.points();
    let t_end = env_m
        .iter()
        .chain(&env_o)
        .map(|b| b.0 + 0.5 * measured.bin_s())
        .fold(0.0, f64::max);
    let (unit, per) = crate::trend::time_unit(t_end);
    let xw = 0.0..(t_end / per).max(1e-6);
    let fw = axis_labels(&xw);
    let ev: Vec<f64> = env_m
        .iter()
        .chain(&env_o)
        .flat_map(|b| [b.1, b.2])
        .collect();
    let ye = range(ev.iter(), true);
    let fe = axis_labels(&ye);
    let mut ch = ChartBuilder::on(area)
        .margin(10)
        .x_label_area_size(50)
        .y_label_area_size(90)
        .caption(
            {
                let cycles = (measured.bin_s() / period_s).round();
                if cycles > 1.0 {
                    format!("whole run: Q(t) peak and trough per {cycles} cycles")
                } else {
                    "whole run: Q(t) peak and trough per cycle".to_string()
                }
            },
            ("sans-serif", 16),
        )
        .build_cartesian_2d(xw, ye)
        .map_err(e)?;
    ch.configure_mesh()
        .disable_x_mesh()
        .y_desc("Q (µL/s)")
        .x_desc(format!("run time ({unit})"))
        .x_label_formatter(&fw)
        .y_label_formatter(&fe)
        .label_style(("sans-serif", 16))
        .axis_desc_style(("sans-serif", 18))
        .draw()
        .map_err(e)?;
    // Lines, not a filled band (a band of a pulsed flow is a solid block): the model's
    // first and wider, the measured over them.
    for (env, color, width) in [(&env_o, CYCLE_NOMINAL, 4), (&env_m, CYCLE_MEASURED, 2)] {
        for hi in [false, true] {
            let pts: Vec<(f64, f64)> = env
                .iter()
                .map(|b| (b.0 / per, if hi { b.2 } else { b.1 }))
                .collect();
            ch.draw_series(LineSeries::new(pts, color.stroke_width(width)))
                .map_err(e)?;
        }
    }
    Ok(())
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
            .build_cartesian_2d(xr.clone(), yq.clone())
            .map_err(e)?;
        let (fx, fy) = (axis_labels(&xr), axis_labels(&yq));
        ch.configure_mesh()
            .x_desc(xdesc)
            .y_desc("Q_av (µL/s)")
            .x_label_formatter(&fx)
            .y_label_formatter(&fy)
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
            band: false,
            marker: true,
        });
        entries.push(Entry {
            label: format!("pump {p}: {model_label}"),
            color: color_of(p),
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
    /// The residual's least-squares line, when the residuals span enough run time to
    /// support one ([`crate::trend::residual_trend`]); drawn over their span only.
    pub residual_trend: Option<crate::trend::ResidualTrend>,
}

const TREND_MEASURED: RGBColor = COLORS[0];
const TREND_MODEL: RGBColor = RGBColor(255, 127, 14);
const TREND_BALANCE: RGBColor = COLORS[2];
const TREND_SLOPE: RGBColor = COLORS[4];
const TREND_RESIDUAL: RGBColor = COLORS[1];
const TREND_LINE: RGBColor = RGBColor(0, 0, 0);

/// The legend of the trend figure: only what [`draw_trend`] draws of `f`.
pub fn trend_legend(f: &TrendFigure) -> Vec<(String, RGBColor)> {
    let any = |g: fn(&crate::trend::CyclePoint) -> f64| {
        f.cycles
            .iter()
            .any(|c| g(c).is_finite() && c.t_s.is_finite())
    };
    let mut out = Vec::new();
    if any(|c| c.measured_ul_s) {
        out.push(("Q_av measured (per cycle, ΔP)".to_string(), TREND_MEASURED));
    }
    if any(|c| c.model_ul_s) {
        out.push(("Q_av model (per cycle)".to_string(), TREND_MODEL));
    }
    if any(|c| c.balance_ul_s) {
        out.push(("Q_av balance, fit so far".to_string(), TREND_BALANCE));
    }
    if f.balance_slope
        .iter()
        .any(|p| p.0.is_finite() && p.1.is_finite())
    {
        out.push((
            format!("balance slope, last {} s", tick_label(f.window_s, 0)),
            TREND_SLOPE,
        ));
    }
    if any(|c| c.residual_ul_s) {
        out.push(("residual measured − model".to_string(), TREND_RESIDUAL));
    }
    if let Some(t) = &f.residual_trend {
        out.push((
            format!(
                "residual trend {:+.2e} µL/s per h",
                t.slope_ul_s_per_s * 3600.0
            ),
            TREND_LINE,
        ));
    }
    out
}

fn draw_trend_on<DB: DrawingBackend>(
    root: &DrawingArea<DB, Shift>,
    title: &str,
    f: &TrendFigure,
) -> Result<(), String> {
    let e = |x: DrawingAreaErrorKind<DB::ErrorType>| x.to_string();
    root.fill(&WHITE).map_err(e)?;
    let body = root.titled(title, ("sans-serif", 26)).map_err(e)?;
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
    let fx = axis_labels(&x);
    let xs = |t: f64| t / per;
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
    let fq = axis_labels(&yq);
    let mut ch = ChartBuilder::on(&top)
        .margin(10)
        .x_label_area_size(30)
        .y_label_area_size(90)
        .build_cartesian_2d(x.clone(), yq)
        .map_err(e)?;
    ch.configure_mesh()
        .y_desc("Q_av (µL/s)")
        .x_label_formatter(&fx)
        .y_label_formatter(&fq)
        .label_style(("sans-serif", 16))
        .axis_desc_style(("sans-serif", 18))
        .draw()
        .map_err(e)?;
    // The model first and wider: the measured curve drawn over it stays visible.
    let (cx, cm) = col(|c| c.model_ul_s);
    for run in runs(&cx, &cm) {
        ch.draw_series(LineSeries::new(run, TREND_MODEL.mix(0.7).stroke_width(4)))
            .map_err(e)?;
    }
    let (_, cq) = col(|c| c.measured_ul_s);
    for run in runs(&cx, &cq) {
        ch.draw_series(LineSeries::new(run, TREND_MEASURED.stroke_width(2)))
            .map_err(e)?;
    }
    let bx: Vec<f64> = f.balance_slope.iter().map(|p| xs(p.0)).collect();
    let by: Vec<f64> = f.balance_slope.iter().map(|p| p.1).collect();
    for run in runs(&bx, &by) {
        ch.draw_series(LineSeries::new(run, TREND_SLOPE.stroke_width(2)))
            .map_err(e)?;
    }
    let (_, cb) = col(|c| c.balance_ul_s);
    for run in runs(&cx, &cb) {
        ch.draw_series(LineSeries::new(run, TREND_BALANCE.stroke_width(2)))
            .map_err(e)?;
    }
    let (_, cr) = col(|c| c.residual_ul_s);
    let mut yr_values = cr.clone();
    if let Some(t) = &f.residual_trend {
        yr_values.extend([t.at(t.t_from_s), t.at(t.t_to_s)]);
    }
    let yr = robust_range(&yr_values, true);
    let fr = axis_labels(&yr);
    let mut ch = ChartBuilder::on(&bottom)
        .margin(10)
        .x_label_area_size(50)
        .y_label_area_size(90)
        .build_cartesian_2d(x.clone(), yr)
        .map_err(e)?;
    ch.configure_mesh()
        .y_desc("residual (µL/s)")
        .x_desc(format!("run time ({unit})"))
        .x_label_formatter(&fx)
        .y_label_formatter(&fr)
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
        ch.draw_series(LineSeries::new(run, TREND_RESIDUAL.stroke_width(2)))
            .map_err(e)?;
    }
    if let Some(t) = &f.residual_trend {
        // Over the residuals' span only: no line beyond the data.
        ch.draw_series(LineSeries::new(
            [t.t_from_s, t.t_to_s].map(|ts| (xs(ts), t.at(ts))),
            TREND_LINE.stroke_width(2),
        ))
        .map_err(e)?;
    }
    let entries: Vec<Entry> = trend_legend(f)
        .into_iter()
        .map(|(label, color)| Entry {
            label,
            color,
            band: false,
            marker: false,
        })
        .collect();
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

    #[test]
    fn tick_labels_never_read_minus_zero() {
        assert_eq!(tick_label(-0.0, 1), "0.0");
        assert_eq!(tick_label(-0.00004, 2), "0.00");
        assert_eq!(tick_label(-1e-17, 0), "0");
        assert_eq!(tick_label(-2.5, 1), "-2.5");
        assert_eq!(tick_label(0.30000000000000004, 1), "0.3");
        assert_eq!(axis_decimals(&(0.0..100.0)), 0);
        assert_eq!(axis_decimals(&(-4.6..14.0)), 0);
        assert_eq!(axis_decimals(&(0.59..0.61)), 3);
        assert_eq!(axis_decimals(&(0.0..1.2)), 1);
    }

    fn band(v: f64, n: usize) -> Band {
        Band {
            mean: vec![v; n],
            std: vec![0.1; n],
        }
    }

    fn folded(lines: bool) -> FoldedCycle {
        let n = 24;
        let none = || Band {
            mean: vec![f64::NAN; n],
            std: vec![f64::NAN; n],
        };
        let mut env = crate::run_figure::Envelope::new(100, 1.2);
        let mut env_model = env.clone();
        for i in 0..200 {
            let t = f64::from(i) * 0.05;
            env.push(t, (t * 5.0).sin() - 0.2);
            env_model.push(t, (t * 5.0).sin());
        }
        FoldedCycle {
            period_s: 1.2,
            steps: 6,
            states: vec![[true, false, false]; 6],
            phase_s: (0..n).map(|b| (b as f64 + 0.5) / n as f64 * 1.2).collect(),
            cycles: 10,
            q_measured: band(0.5, n),
            q_nominal: band(0.6, n),
            q_fitted: None,
            lines_measured: if lines {
                [band(10.0, n), band(-10.0, n), band(5.0, n)]
            } else {
                [none(), none(), none()]
            },
            lines_model: if lines {
                [band(11.0, n), band(-9.0, n), band(6.0, n)]
            } else {
                [none(), none(), none()]
            },
            residual: band(-0.1, n),
            envelope_measured: env,
            envelope_model: env_model,
        }
    }

    fn temp_svg(tag: &str) -> PathBuf {
        std::env::temp_dir().join(format!(
            "pumpbench-figures-{tag}-{}.svg",
            std::process::id()
        ))
    }

    #[test]
    fn the_cycle_legend_lists_only_what_is_drawn() {
        let labels =
            |f: &FoldedCycle| -> Vec<String> { cycle_legend(f).into_iter().map(|e| e.0).collect() };
        // An import without line pressures: no line entries.
        let without = labels(&folded(false));
        assert!(without.iter().all(|l| !l.contains("line ")), "{without:?}");
        assert!(without.iter().any(|l| l.contains("Q model, nominal")));
        assert!(without.iter().all(|l| !l.contains("fitted")));
        let with = labels(&folded(true));
        assert_eq!(with.iter().filter(|l| l.starts_with("line ")).count(), 6);
        assert!(with.iter().any(|l| l.starts_with("whole run: measured")));
        // And the drawn SVG says the same, with no -0 tick.
        let path = temp_svg("cycle");
        draw_cycle(&path, "run.mcap: pump III", &folded(false), true).unwrap();
        let text = std::fs::read_to_string(&path).unwrap();
        let _ = std::fs::remove_file(&path);
        assert!(text.contains("run.mcap: pump III"));
        assert!(!text.contains("line V1 p"), "a legend entry for no line");
        assert!(text.contains("Q model, nominal"));
        assert!(
            !text.contains(">-0<") && !text.contains(">-0.0<"),
            "a -0 tick"
        );
    }

    fn trend_figure(span_s: f64, balance: bool) -> TrendFigure {
        let n = 40;
        let cycles: Vec<crate::trend::CyclePoint> = (0..n)
            .map(|i| {
                let t = span_s * f64::from(i) / f64::from(n - 1);
                crate::trend::CyclePoint {
                    t_s: t,
                    measured_ul_s: 0.6 + 0.001 * (t * 3.0).sin(),
                    model_ul_s: 0.6,
                    balance_ul_s: 0.6,
                    residual_ul_s: 0.001 * (t * 3.0).sin() + 1e-5 * t,
                }
            })
            .collect();
        let residuals: Vec<(f64, f64)> = cycles.iter().map(|c| (c.t_s, c.residual_ul_s)).collect();
        TrendFigure {
            cycles,
            balance_slope: if balance {
                vec![(span_s, 0.6), (span_s + 1.0, 0.601)]
            } else {
                Vec::new()
            },
            window_s: 60.0,
            residual_trend: crate::trend::residual_trend(&residuals).ok(),
        }
    }

    #[test]
    fn a_short_trend_figure_draws_no_trend_and_no_slope_it_lacks() {
        let short = trend_figure(12.0, false);
        assert!(short.residual_trend.is_none());
        let labels: Vec<String> = trend_legend(&short).into_iter().map(|e| e.0).collect();
        assert!(labels.iter().all(|l| !l.contains("per h")), "{labels:?}");
        assert!(
            labels.iter().all(|l| !l.contains("balance slope")),
            "{labels:?}"
        );
        let path = temp_svg("trend-short");
        draw_trend(&path, "short.mcap", &short, true).unwrap();
        let text = std::fs::read_to_string(&path).unwrap();
        let _ = std::fs::remove_file(&path);
        assert!(!text.contains("per h") && !text.contains("balance slope"));
        // Two hours: the trend is given, drawn over the data's span only.
        let long = trend_figure(7200.0, true);
        let t = long.residual_trend.expect("a trend over 2 h");
        assert_eq!((t.t_from_s, t.t_to_s), (0.0, 7200.0));
        let labels: Vec<String> = trend_legend(&long).into_iter().map(|e| e.0).collect();
        assert!(labels.iter().any(|l| l.contains("per h")), "{labels:?}");
        assert!(
            labels.iter().any(|l| l == "balance slope, last 60 s"),
            "{labels:?}"
        );
    }
}
