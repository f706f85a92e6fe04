//! The picture of one run (`run --plot`), readable at any length: the last few cycles in
//! full (the line pressures and Q(t), measured drawn over the model, the steps marked), and
//! the whole run below as an envelope of Q(t) (its peak and trough per cycle, or per a few
//! cycles on long runs) and Q_av per cycle (min–max and mean of neighbouring cycles on long
//! runs).
//!
//! Memory is bounded whatever the run's length: the last cycles are a time window, the
//! envelope has at most [`ENVELOPE_BINS`] bins (neighbours merge as the run grows), and
//! Q_av per cycle at most [`CYCLE_POINTS`] points (neighbours averaged likewise).

use crate::figures::{axis_labels, legend, runs, Entry, FigureError, COLORS};
use plotters::{coord::Shift, prelude::*};
use pumpbench_host_core::{events::RunEvent, topics::LineCodes};
use std::{collections::VecDeque, ops::Range, path::Path};

/// Bins of the whole-run envelope at most.
pub const ENVELOPE_BINS: usize = 400;
/// Points of the whole-run Q_av per cycle at most.
pub const CYCLE_POINTS: usize = 300;
/// Cycles drawn in full.
pub const LAST_CYCLES: usize = 3;

/// One bin of an [`Envelope`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EnvelopeBin {
    /// Smallest value, +∞ when empty.
    pub lo: f64,
    /// Largest value, −∞ when empty.
    pub hi: f64,
    /// Values counted.
    pub n: u64,
}

impl EnvelopeBin {
    const EMPTY: EnvelopeBin = EnvelopeBin {
        lo: f64::INFINITY,
        hi: f64::NEG_INFINITY,
        n: 0,
    };
    fn merge(self, o: EnvelopeBin) -> EnvelopeBin {
        EnvelopeBin {
            lo: self.lo.min(o.lo),
            hi: self.hi.max(o.hi),
            n: self.n + o.n,
        }
    }
}

/// Min and max of a quantity per time bin from run time 0, in at most `cap` bins: when a
/// value falls beyond the last bin, neighbouring bins merge in pairs (the bin width
/// doubles).
#[derive(Debug, Clone, PartialEq)]
pub struct Envelope {
    bin_s: f64,
    cap: usize,
    bins: Vec<EnvelopeBin>,
}

impl Default for Envelope {
    fn default() -> Self {
        Envelope::new(ENVELOPE_BINS, 0.01)
    }
}

impl Envelope {
    /// An empty envelope of at most `cap` bins (at least 2), each `bin_s` wide at first.
    pub fn new(cap: usize, bin_s: f64) -> Self {
        Envelope {
            bin_s: if bin_s.is_finite() && bin_s > 0.0 {
                bin_s
            } else {
                0.01
            },
            cap: cap.max(2),
            bins: Vec::new(),
        }
    }

    /// Counts `v` at run time `t_s` (non-finite values and negative times are ignored).
    pub fn push(&mut self, t_s: f64, v: f64) {
        if !(t_s.is_finite() && v.is_finite() && t_s >= 0.0) {
            return;
        }
        let mut i = (t_s / self.bin_s) as usize;
        while i >= self.cap {
            self.bins = self
                .bins
                .chunks(2)
                .map(|c| {
                    c.iter()
                        .copied()
                        .fold(EnvelopeBin::EMPTY, EnvelopeBin::merge)
                })
                .collect();
            self.bin_s *= 2.0;
            i = (t_s / self.bin_s) as usize;
        }
        if self.bins.len() <= i {
            self.bins.resize(i + 1, EnvelopeBin::EMPTY);
        }
        let b = &mut self.bins[i];
        b.lo = b.lo.min(v);
        b.hi = b.hi.max(v);
        b.n += 1;
    }

    /// The bin width now, s.
    pub fn bin_s(&self) -> f64 {
        self.bin_s
    }

    /// The bins with values: (the bin's centre in run time s, min, max).
    pub fn points(&self) -> Vec<(f64, f64, f64)> {
        self.bins
            .iter()
            .enumerate()
            .filter(|(_, b)| b.n > 0)
            .map(|(i, b)| ((i as f64 + 0.5) * self.bin_s, b.lo, b.hi))
            .collect()
    }
}

/// One sample of the last cycles.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RecentRow {
    /// Run time, s.
    pub t_s: f64,
    /// Measured Q, µL/s (NaN: not calibrated yet).
    pub q_measured_ul_s: f64,
    /// The model's outlet Q, µL/s.
    pub q_model_ul_s: f64,
    /// Measured line pressures V1, C, V2, kPa (None: no line sensors).
    pub lines_measured_kpa: Option<[f64; 3]>,
    /// Model line pressures V1, C, V2, kPa.
    pub lines_model_kpa: [f64; 3],
}

/// One point of Q_av per cycle (neighbouring cycles averaged on long runs).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CycleRow {
    /// Run time of the cycle's end, s.
    pub t_s: f64,
    /// Q_av measured (NaN while uncalibrated), µL/s.
    pub measured_ul_s: f64,
    /// The smallest measured Q_av of the cycles averaged, µL/s.
    pub measured_lo_ul_s: f64,
    /// The largest, µL/s.
    pub measured_hi_ul_s: f64,
    /// Q_av of the model, µL/s.
    pub model_ul_s: f64,
    /// The balance's Q_av so far (NaN: unknown), µL/s.
    pub balance_ul_s: f64,
    /// Cycles averaged into the point.
    pub n: u32,
}

/// What the run picture draws, gathered from the run's events as they come.
#[derive(Debug, Clone, PartialEq)]
pub struct RunPicture {
    /// The cycle T, s.
    pub period_s: f64,
    /// The last cycles' samples (the last [`LAST_CYCLES`] · T of run time).
    pub recent: VecDeque<RecentRow>,
    /// The step edges in the last cycles: run time s, step index, line states.
    pub steps: VecDeque<(f64, u8, LineCodes)>,
    /// Whole run: measured Q.
    pub envelope_measured: Envelope,
    /// Whole run: the model's Q.
    pub envelope_model: Envelope,
    /// Whole run: Q_av per cycle.
    pub cycles: Vec<CycleRow>,
    /// The last run time seen, s.
    pub last_t_s: f64,
    q: VecDeque<(f64, f64)>,
    model: VecDeque<f64>,
    lines: VecDeque<(Option<[f64; 3]>, [f64; 3])>,
}

impl RunPicture {
    /// An empty picture of a run with cycle `period_s`.
    pub fn new(period_s: f64) -> Self {
        let period_s = if period_s.is_finite() && period_s > 0.0 {
            period_s
        } else {
            1.0
        };
        RunPicture {
            period_s,
            recent: VecDeque::new(),
            steps: VecDeque::new(),
            // Bins of whole cycles (run time 0 is a cycle's start): peak and trough per cycle.
            envelope_measured: Envelope::new(ENVELOPE_BINS, period_s),
            envelope_model: Envelope::new(ENVELOPE_BINS, period_s),
            cycles: Vec::new(),
            last_t_s: f64::NAN,
            q: VecDeque::new(),
            model: VecDeque::new(),
            lines: VecDeque::new(),
        }
    }

    fn window_s(&self) -> f64 {
        LAST_CYCLES as f64 * self.period_s
    }

    /// Takes one of the run's events (the flows, line pressures, steps and per-cycle Q_av;
    /// others are ignored). The core emits a sample's Q, model Q and line pressures
    /// together, so they are paired in order.
    pub fn on_event(&mut self, ev: &RunEvent) {
        match ev {
            RunEvent::QMeasured(q) => {
                let v = if q.calibrated {
                    q.q_ul_s.unwrap_or(f64::NAN)
                } else {
                    f64::NAN
                };
                self.envelope_measured.push(q.t_s, v);
                self.q.push_back((q.t_s, v));
            }
            RunEvent::ModelQ(m) => {
                self.envelope_model.push(m.t_s, m.q_out_ul_s);
                self.model.push_back(m.q_out_ul_s);
            }
            RunEvent::Lines(l) => self.lines.push_back((l.measured_kpa, l.model_kpa)),
            RunEvent::Step(s) => {
                self.steps.push_back((s.t_s, s.step_index, s.lines));
            }
            RunEvent::CycleQav(c) => self.push_cycle(CycleRow {
                t_s: c.t_end_s,
                measured_ul_s: c.q_av_measured_ul_s.unwrap_or(f64::NAN),
                measured_lo_ul_s: c.q_av_measured_ul_s.unwrap_or(f64::NAN),
                measured_hi_ul_s: c.q_av_measured_ul_s.unwrap_or(f64::NAN),
                model_ul_s: c.q_av_model_ul_s,
                balance_ul_s: c.q_av_balance_ul_s.unwrap_or(f64::NAN),
                n: 1,
            }),
            _ => return,
        }
        self.pair();
    }

    fn pair(&mut self) {
        // A stream that lacks one of the three (an older core) does not hold the others
        // back for ever.
        let stuck = self.q.len().max(self.model.len()).max(self.lines.len()) > 4096;
        while !self.q.is_empty() && ((!self.model.is_empty() && !self.lines.is_empty()) || stuck) {
            let Some((t_s, q)) = self.q.pop_front() else {
                break;
            };
            let model = self.model.pop_front().unwrap_or(f64::NAN);
            let (measured, model_lines) = self.lines.pop_front().unwrap_or((None, [f64::NAN; 3]));
            self.recent.push_back(RecentRow {
                t_s,
                q_measured_ul_s: q,
                q_model_ul_s: model,
                lines_measured_kpa: measured,
                lines_model_kpa: model_lines,
            });
            if t_s.is_finite() {
                self.last_t_s = t_s;
            }
        }
        if self.stuck_other() {
            self.model.clear();
            self.lines.clear();
        }
        let from = self.last_t_s - self.window_s();
        while self.recent.front().is_some_and(|r| r.t_s < from) {
            self.recent.pop_front();
        }
        while self.steps.front().is_some_and(|s| s.0 < from) {
            self.steps.pop_front();
        }
    }

    fn stuck_other(&self) -> bool {
        self.q.is_empty() && (self.model.len() > 4096 || self.lines.len() > 4096)
    }

    fn push_cycle(&mut self, c: CycleRow) {
        if self.cycles.len() >= CYCLE_POINTS {
            self.cycles = self.cycles.chunks(2).map(average_cycles).collect();
        }
        // After a merge, new cycles join the last point until it holds as many as the rest.
        let per = self.cycles.first().map_or(1, |p| p.n);
        match self.cycles.last_mut() {
            Some(last) if last.n < per => *last = average_cycles(&[*last, c]),
            _ => self.cycles.push(c),
        }
    }

    /// True when there is something to draw.
    pub fn is_empty(&self) -> bool {
        self.recent.is_empty() && self.cycles.is_empty()
    }
}

/// A per-cycle Q_av value beyond the Q_av panel's range: drawn as an arrow at the edge
/// it lies beyond, with its value.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BeyondMark {
    /// Run time of the point, s.
    pub t_s: f64,
    /// Its value, µL/s.
    pub value_ul_s: f64,
    /// Above the panel (else below).
    pub above: bool,
    /// The colour of its series.
    pub color: RGBColor,
}

/// One series of the Q_av panel: its value per point, its colour, and the one side it may
/// lie beyond (`None`: either).
type Series = (fn(&CycleRow) -> f64, RGBColor, Option<bool>);

/// Marks at most this many runs of points beyond the panel per series and side (the most
/// extreme ones).
const BEYOND_MARKS: usize = 3;

/// The Q_av panel's y range: robust against a start-up transient (the balance's first
/// estimates), holding the min–max band too (else a long run's band fills the panel).
pub fn qav_range(p: &RunPicture) -> Range<f64> {
    let cv: Vec<f64> = p
        .cycles
        .iter()
        .flat_map(|c| {
            [
                c.measured_ul_s,
                c.model_ul_s,
                c.balance_ul_s,
                c.measured_lo_ul_s,
                c.measured_hi_ul_s,
            ]
        })
        .collect();
    crate::figures::robust_range(&cv, false)
}

/// What of the Q_av panel's series lies beyond `range`: per series and side, one mark for
/// each run of consecutive points beyond it, at its most extreme point.
pub fn qav_beyond(p: &RunPicture, range: &Range<f64>) -> Vec<BeyondMark> {
    let series: [Series; 5] = [
        (|c| c.model_ul_s, MODEL, None),
        (|c| c.balance_ul_s, BALANCE, None),
        (|c| c.measured_ul_s, MEASURED, None),
        // The band's edges, each on its own side.
        (|c| c.measured_hi_ul_s, MEASURED, Some(true)),
        (|c| c.measured_lo_ul_s, MEASURED, Some(false)),
    ];
    let mut out = Vec::new();
    for (get, color, side) in series {
        for above in [true, false] {
            if side.is_some_and(|s| s != above) {
                continue;
            }
            let outside = |v: f64| {
                v.is_finite()
                    && if above {
                        v > range.end
                    } else {
                        v < range.start
                    }
            };
            let mut marks: Vec<BeyondMark> = Vec::new();
            let mut open = false;
            for c in &p.cycles {
                let v = get(c);
                if !outside(v) {
                    open = false;
                    continue;
                }
                let further = |m: &BeyondMark| {
                    if above {
                        v > m.value_ul_s
                    } else {
                        v < m.value_ul_s
                    }
                };
                match marks.last_mut() {
                    Some(m) if open => {
                        if further(m) {
                            m.t_s = c.t_s;
                            m.value_ul_s = v;
                        }
                    }
                    _ => marks.push(BeyondMark {
                        t_s: c.t_s,
                        value_ul_s: v,
                        above,
                        color,
                    }),
                }
                open = true;
            }
            marks.sort_by(|a, b| {
                let (a, b) = (a.value_ul_s, b.value_ul_s);
                if above {
                    b.total_cmp(&a)
                } else {
                    a.total_cmp(&b)
                }
            });
            marks.truncate(BEYOND_MARKS);
            // The same point of the mean and the band's edge (one cycle a point): once.
            marks.retain(|m| {
                !out.iter().any(|o: &BeyondMark| {
                    o.above == m.above && o.t_s == m.t_s && o.value_ul_s == m.value_ul_s
                })
            });
            out.extend(marks);
        }
    }
    // Marks that would overlap (within 3 % of the run of each other, on the same side):
    // one arrow, at the most extreme of them.
    let near = 0.03 * p.cycles.iter().map(|c| c.t_s).fold(0.0, f64::max);
    out.sort_by(|a, b| a.t_s.total_cmp(&b.t_s));
    let mut merged: Vec<BeyondMark> = Vec::new();
    for m in out {
        let further = |o: &BeyondMark| {
            if m.above {
                m.value_ul_s > o.value_ul_s
            } else {
                m.value_ul_s < o.value_ul_s
            }
        };
        match merged
            .iter_mut()
            .rev()
            .find(|o| o.above == m.above && (m.t_s - o.t_s).abs() <= near)
        {
            Some(o) => {
                if further(o) {
                    *o = m;
                }
            }
            None => merged.push(m),
        }
    }
    merged
}

/// The mean of per-cycle points, weighted by their cycles (NaN values left out).
fn average_cycles(p: &[CycleRow]) -> CycleRow {
    let n: u32 = p.iter().map(|c| c.n).sum();
    let mean = |g: fn(&CycleRow) -> f64| {
        let (s, w) = p
            .iter()
            .filter(|c| g(c).is_finite())
            .fold((0.0, 0.0), |(s, w), c| {
                (s + g(c) * f64::from(c.n), w + f64::from(c.n))
            });
        if w > 0.0 {
            s / w
        } else {
            f64::NAN
        }
    };
    CycleRow {
        t_s: p.last().map_or(f64::NAN, |c| c.t_s),
        measured_ul_s: mean(|c| c.measured_ul_s),
        measured_lo_ul_s: p
            .iter()
            .map(|c| c.measured_lo_ul_s)
            .filter(|v| v.is_finite())
            .fold(f64::NAN, f64::min),
        measured_hi_ul_s: p
            .iter()
            .map(|c| c.measured_hi_ul_s)
            .filter(|v| v.is_finite())
            .fold(f64::NAN, f64::max),
        model_ul_s: mean(|c| c.model_ul_s),
        balance_ul_s: mean(|c| c.balance_ul_s),
        n,
    }
}

fn span<'a>(values: impl Iterator<Item = &'a f64>, include_zero: bool) -> Range<f64> {
    crate::figures::range(values, include_zero)
}

/// Which lines are high (+p0) from a step on, e.g. "2 V1+V2".
fn step_text(k: u8, l: LineCodes) -> String {
    let names = [("V1", l.v1_state), ("C", l.c_state), ("V2", l.v2_state)];
    let up: Vec<&str> = names
        .iter()
        .filter(|(_, s)| *s == 1)
        .map(|(n, _)| *n)
        .collect();
    format!(
        "{} {}",
        u32::from(k) + 1,
        if up.is_empty() {
            "-".to_string()
        } else {
            up.join("+")
        }
    )
}

/// The legend of the run picture: only what [`draw_run`] draws of `p`.
pub fn run_legend(p: &RunPicture) -> Vec<(String, RGBColor, bool)> {
    let mut out = Vec::new();
    let has_measured_lines = p.recent.iter().any(|r| {
        r.lines_measured_kpa
            .is_some_and(|l| l.iter().any(|v| v.is_finite()))
    });
    for (k, name) in ["V1", "C", "V2"].iter().enumerate() {
        if has_measured_lines {
            out.push((format!("line {name} p, measured"), LINE_COLORS[k], false));
        }
        if p.recent.iter().any(|r| r.lines_model_kpa[k].is_finite()) {
            out.push((format!("line {name} p, model"), LINE_MODEL_COLORS[k], false));
        }
    }
    if p.recent.iter().any(|r| r.q_measured_ul_s.is_finite()) {
        out.push(("Q measured (calibrated)".into(), MEASURED, false));
    }
    if p.recent.iter().any(|r| r.q_model_ul_s.is_finite()) {
        out.push(("Q model (outlet)".into(), MODEL, false));
    }
    if !p.steps.is_empty() {
        out.push(("step edges: k, lines at +p0".into(), STEP, false));
    }
    if !p.envelope_measured.points().is_empty() {
        out.push(("Q measured, peak and trough".into(), MEASURED, false));
    }
    if !p.envelope_model.points().is_empty() {
        out.push(("Q model, peak and trough".into(), MODEL, false));
    }
    let any = |g: fn(&CycleRow) -> f64| p.cycles.iter().any(|c| g(c).is_finite());
    if any(|c| c.measured_ul_s) {
        if p.cycles.iter().any(|c| c.n > 1) {
            out.push(("Q_av measured, mean, range".into(), MEASURED, true));
        } else {
            out.push(("Q_av measured, per cycle".into(), MEASURED, false));
        }
    }
    if any(|c| c.model_ul_s) {
        out.push(("Q_av model, per cycle".into(), MODEL, false));
    }
    if any(|c| c.balance_ul_s) {
        out.push(("Q_av balance, fit so far".into(), BALANCE, false));
    }
    out
}

const LINE_COLORS: [RGBColor; 3] = [COLORS[0], COLORS[1], COLORS[2]];
const LINE_MODEL_COLORS: [RGBColor; 3] = [
    RGBColor(158, 202, 225),
    RGBColor(250, 160, 160),
    RGBColor(161, 217, 155),
];
const MEASURED: RGBColor = RGBColor(31, 119, 180);
const MODEL: RGBColor = RGBColor(255, 127, 14);
const BALANCE: RGBColor = RGBColor(44, 160, 44);
const STEP: RGBColor = RGBColor(120, 120, 120);

/// The whole run's Q_av per cycle (or per group of cycles, with the measured band): the
/// model, the balance and the measured; what lies beyond the panel's range is marked at its
/// edge with its value. `xw`: the run-time axis in units of `per` seconds.
fn draw_qav_panel<DB: DrawingBackend>(
    b_right: &DrawingArea<DB, Shift>,
    p: &RunPicture,
    xw: &std::ops::Range<f64>,
    per: f64,
    xdesc: &str,
) -> Result<(), String> {
    let e = |x: DrawingAreaErrorKind<DB::ErrorType>| x.to_string();
    let small = ("sans-serif", 15);
    let axis = ("sans-serif", 17);
    let fw = axis_labels(xw);
    // The whole run: Q_av per cycle; what lies beyond the range is marked at its edge.
    let yc = qav_range(p);
    let beyond = qav_beyond(p, &yc);
    let n_per = p.cycles.first().map_or(1, |c| c.n);
    let mut ch = ChartBuilder::on(b_right)
        .margin(8)
        .x_label_area_size(44)
        .y_label_area_size(80)
        .caption(
            format!(
                "whole run: Q_av per {}{}",
                if n_per > 1 {
                    format!("{n_per} cycles")
                } else {
                    "cycle".to_string()
                },
                match (
                    beyond.iter().any(|m| m.above),
                    beyond.iter().any(|m| !m.above)
                ) {
                    (true, true) => "; \u{25b2}\u{25bc} beyond the panel",
                    (true, false) => "; \u{25b2} beyond the panel",
                    (false, true) => "; \u{25bc} beyond the panel",
                    (false, false) => "",
                }
            ),
            ("sans-serif", 17),
        )
        .build_cartesian_2d(xw.clone(), yc.clone())
        .map_err(e)?;
    let fc = axis_labels(&yc);
    ch.configure_mesh()
        .disable_x_mesh()
        .y_desc("Q_av (µL/s)")
        .x_desc(xdesc)
        .x_label_formatter(&fw)
        .y_label_formatter(&fc)
        .label_style(small)
        .axis_desc_style(axis)
        .draw()
        .map_err(e)?;
    let ct: Vec<f64> = p.cycles.iter().map(|c| c.t_s / per).collect();
    if p.cycles.iter().any(|c| c.n > 1) {
        let lo: Vec<f64> = p.cycles.iter().map(|c| c.measured_lo_ul_s).collect();
        let hi: Vec<f64> = p.cycles.iter().map(|c| c.measured_hi_ul_s).collect();
        for (l, h) in runs(&ct, &lo).into_iter().zip(runs(&ct, &hi)) {
            let poly: Vec<(f64, f64)> = h.iter().copied().chain(l.iter().rev().copied()).collect();
            ch.draw_series(std::iter::once(Polygon::new(
                poly,
                MEASURED.mix(0.25).filled(),
            )))
            .map_err(e)?;
        }
    }
    for (g, color, width) in [
        (
            (|c: &CycleRow| c.model_ul_s) as fn(&CycleRow) -> f64,
            MODEL,
            4,
        ),
        (|c: &CycleRow| c.balance_ul_s, BALANCE, 2),
        (|c: &CycleRow| c.measured_ul_s, MEASURED, 2),
    ] {
        let v: Vec<f64> = p.cycles.iter().map(g).collect();
        for run in runs(&ct, &v) {
            if run.len() == 1 {
                ch.draw_series(std::iter::once(Circle::new(run[0], 3, color.filled())))
                    .map_err(e)?;
            } else {
                ch.draw_series(LineSeries::new(run, color.stroke_width(width)))
                    .map_err(e)?;
            }
        }
    }
    // An arrow at the edge, at the most extreme value of each run of points beyond it,
    // with that value.
    for m in &beyond {
        let (y, tip, base, text_dy) = if m.above {
            (yc.end, 0, 11, 1)
        } else {
            (yc.start, 0, -11, -16)
        };
        let mark = EmptyElement::at((m.t_s / per, y))
            + Polygon::new(vec![(0, tip), (-6, base), (6, base)], m.color.filled())
            + Text::new(
                format!("{:.3}", m.value_ul_s),
                (9, text_dy),
                ("sans-serif", 14).into_font().color(&m.color),
            );
        ch.plotting_area().draw(&mark).map_err(e)?;
    }

    Ok(())
}

fn draw_run_on<DB: DrawingBackend>(
    root: &DrawingArea<DB, Shift>,
    title: &str,
    p: &RunPicture,
) -> Result<(), String> {
    let e = |x: DrawingAreaErrorKind<DB::ErrorType>| x.to_string();
    root.fill(&WHITE).map_err(e)?;
    let body = root.titled(title, ("sans-serif", 26)).map_err(e)?;
    let (w, _) = body.dim_in_pixel();
    let (plots, side) = body.split_horizontally(w - 300);
    let h = plots.dim_in_pixel().1;
    let (top, rest) = plots.split_vertically(h * 30 / 100);
    let (mid, bottom) = rest.split_vertically(h * 35 / 100);
    let (b_left, b_right) = bottom.split_horizontally(plots.dim_in_pixel().0 / 2);
    let t0 = p.recent.front().map_or(0.0, |r| r.t_s);
    let t1 = p.recent.back().map_or(1.0, |r| r.t_s).max(t0 + 1e-6);
    let x = t0..t1;
    let t: Vec<f64> = p.recent.iter().map(|r| r.t_s).collect();
    let small = ("sans-serif", 15);
    let axis = ("sans-serif", 17);

    // The last cycles: line pressures, the model under the measured.
    let mut pvals: Vec<f64> = Vec::new();
    for r in &p.recent {
        pvals.extend(r.lines_model_kpa);
        if let Some(m) = r.lines_measured_kpa {
            pvals.extend(m);
        }
    }
    let yp = span(pvals.iter(), false);
    let mut ch = ChartBuilder::on(&top)
        .margin(8)
        .margin_right(20)
        .x_label_area_size(28)
        .y_label_area_size(80)
        .caption(
            format!("last {LAST_CYCLES} cycles: line pressures"),
            ("sans-serif", 17),
        )
        .build_cartesian_2d(x.clone(), yp.clone())
        .map_err(e)?;
    let (fx, fy) = (axis_labels(&x), axis_labels(&yp));
    ch.configure_mesh()
        .disable_x_mesh()
        .y_desc("p (kPa)")
        .x_label_formatter(&fx)
        .y_label_formatter(&fy)
        .label_style(small)
        .axis_desc_style(axis)
        .draw()
        .map_err(e)?;
    for (k, color) in LINE_MODEL_COLORS.iter().enumerate() {
        let model: Vec<f64> = p.recent.iter().map(|r| r.lines_model_kpa[k]).collect();
        for run in runs(&t, &model) {
            ch.draw_series(LineSeries::new(run, color.stroke_width(5)))
                .map_err(e)?;
        }
    }
    for (k, color) in LINE_COLORS.iter().enumerate() {
        let measured: Vec<f64> = p
            .recent
            .iter()
            .map(|r| r.lines_measured_kpa.map_or(f64::NAN, |m| m[k]))
            .collect();
        for run in runs(&t, &measured) {
            ch.draw_series(LineSeries::new(run, color.stroke_width(2)))
                .map_err(e)?;
        }
    }
    for (ts, _, _) in &p.steps {
        ch.draw_series(std::iter::once(PathElement::new(
            vec![(*ts, yp.start), (*ts, yp.end)],
            STEP.mix(0.6).stroke_width(1),
        )))
        .map_err(e)?;
    }

    // The last cycles: Q(t), the model under the measured, the steps marked.
    let qvals: Vec<f64> = p
        .recent
        .iter()
        .flat_map(|r| [r.q_measured_ul_s, r.q_model_ul_s])
        .collect();
    let yq = span(qvals.iter(), true);
    let mut ch = ChartBuilder::on(&mid)
        .margin(8)
        .margin_top(28)
        .margin_right(20)
        .x_label_area_size(44)
        .y_label_area_size(80)
        .build_cartesian_2d(x.clone(), yq.clone())
        .map_err(e)?;
    let fq = axis_labels(&yq);
    ch.configure_mesh()
        .disable_x_mesh()
        .y_desc("Q (µL/s)")
        .x_desc("run time (s)")
        .x_label_formatter(&fx)
        .y_label_formatter(&fq)
        .label_style(small)
        .axis_desc_style(axis)
        .draw()
        .map_err(e)?;
    for (i, (ts, k, lines)) in p.steps.iter().enumerate() {
        ch.draw_series(std::iter::once(PathElement::new(
            vec![(*ts, yq.start), (*ts, yq.end)],
            STEP.mix(0.6).stroke_width(1),
        )))
        .map_err(e)?;
        let (px, _) = ch.backend_coord(&(*ts, yq.end));
        let (right, _) = ch.backend_coord(&(x.end, yq.end));
        if px > right - 50 {
            // Too near the panel's end for its label.
            continue;
        }
        mid.draw(&Text::new(
            step_text(*k, *lines),
            // Staggered in two rows: neighbouring labels do not overlap.
            (
                px - mid.get_base_pixel().0 + 3,
                if i % 2 == 0 { 0 } else { 12 },
            ),
            ("sans-serif", 13).into_font().color(&STEP),
        ))
        .map_err(e)?;
    }
    let model: Vec<f64> = p.recent.iter().map(|r| r.q_model_ul_s).collect();
    for run in runs(&t, &model) {
        ch.draw_series(LineSeries::new(run, MODEL.mix(0.55).stroke_width(5)))
            .map_err(e)?;
    }
    let measured: Vec<f64> = p.recent.iter().map(|r| r.q_measured_ul_s).collect();
    for run in runs(&t, &measured) {
        ch.draw_series(LineSeries::new(run, MEASURED.stroke_width(2)))
            .map_err(e)?;
    }

    // The whole run: the envelope of Q(t).
    crate::figures::draw_whole_run(&b_left, &p.envelope_measured, &p.envelope_model, p.period_s)?;
    let t_end = p
        .envelope_measured
        .points()
        .iter()
        .chain(&p.envelope_model.points())
        .map(|b| b.0 + 0.5 * p.envelope_measured.bin_s())
        .chain(p.cycles.iter().map(|c| c.t_s))
        .fold(0.0, f64::max);
    let (unit, per) = crate::trend::time_unit(t_end);
    let xw = 0.0..(t_end / per).max(1e-6);
    let xdesc = format!("run time ({unit})");

    draw_qav_panel(&b_right, p, &xw, per, &xdesc)?;

    let entries: Vec<Entry> = run_legend(p)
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

/// Draws the run picture to `path` (`.png` or `.svg`).
pub fn draw_run(
    path: &Path,
    title: &str,
    p: &RunPicture,
    overwrite: bool,
) -> Result<(), FigureError> {
    if p.is_empty() {
        return Err(FigureError::Empty("the run gave no sample"));
    }
    crate::figures::render(
        path,
        overwrite,
        |a| draw_run_on(a, title, p),
        |a| draw_run_on(a, title, p),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_envelope_stays_bounded_and_keeps_the_extremes() {
        let mut e = Envelope::new(8, 0.5);
        for i in 0..1000 {
            let t = f64::from(i) * 0.1;
            e.push(t, if i == 537 { 99.0 } else { (t).sin() });
        }
        let pts = e.points();
        assert!(pts.len() <= 8, "{}", pts.len());
        assert!(e.bin_s() >= 100.0 / 8.0);
        let hi = pts.iter().map(|p| p.2).fold(f64::MIN, f64::max);
        assert_eq!(hi, 99.0);
        let lo = pts.iter().map(|p| p.1).fold(f64::MAX, f64::min);
        assert!(lo < -0.99);
        e.push(f64::NAN, 1.0);
        e.push(-1.0, 1.0);
        assert_eq!(e.points().len(), pts.len());
    }

    #[test]
    fn cycle_points_merge_but_keep_the_weighted_mean() {
        let mut p = RunPicture::new(1.0);
        let n = CYCLE_POINTS * 3 + 5;
        for i in 0..n {
            p.push_cycle(CycleRow {
                t_s: i as f64,
                measured_ul_s: 1.0,
                measured_lo_ul_s: 1.0 - (i % 7) as f64,
                measured_hi_ul_s: 1.0 + (i % 5) as f64,
                model_ul_s: i as f64,
                balance_ul_s: f64::NAN,
                n: 1,
            });
        }
        assert!(p.cycles.len() <= CYCLE_POINTS);
        let total: u32 = p.cycles.iter().map(|c| c.n).sum();
        assert_eq!(total as usize, n);
        let mean = p
            .cycles
            .iter()
            .map(|c| c.model_ul_s * f64::from(c.n))
            .sum::<f64>()
            / total as f64;
        assert!((mean - (n - 1) as f64 / 2.0).abs() < 1e-6, "{mean}");
        assert!(p.cycles.iter().all(|c| c.balance_ul_s.is_nan()));
        // Each point's spread holds its cycles'; all together, every cycle's.
        assert!(p
            .cycles
            .iter()
            .all(|c| c.measured_lo_ul_s <= 1.0 && c.measured_hi_ul_s >= 1.0));
        let lo = p
            .cycles
            .iter()
            .map(|c| c.measured_lo_ul_s)
            .fold(f64::MAX, f64::min);
        let hi = p
            .cycles
            .iter()
            .map(|c| c.measured_hi_ul_s)
            .fold(f64::MIN, f64::max);
        assert_eq!((lo, hi), (-5.0, 5.0));
    }

    fn picture(lines_measured: bool) -> RunPicture {
        use pumpbench_host_core::topics::{CycleQav, LinePressures, ModelQ, QMeasured, UnitStep};
        let mut p = RunPicture::new(1.2);
        for i in 0..6000u32 {
            let t = f64::from(i) * 0.01;
            if i % 20 == 0 {
                p.on_event(&RunEvent::Step(UnitStep {
                    t_s: t,
                    t_unit_us: u64::from(i) * 10_000,
                    step_index: ((i / 20) % 6) as u8,
                    cycle_index: i / 120,
                    lines: LineCodes {
                        v1_state: 1,
                        c_state: 0,
                        v2_state: 1,
                    },
                }));
            }
            p.on_event(&RunEvent::QMeasured(QMeasured {
                t_s: t,
                q_ul_s: Some((t * 5.0).sin() - 0.1),
                calibrated: t > 3.0,
            }));
            p.on_event(&RunEvent::ModelQ(ModelQ {
                t_s: t,
                q_out_ul_s: (t * 5.0).sin(),
                q_in_ul_s: 0.0,
                q_v1_ul_s: 0.0,
                q_c_ul_s: 0.0,
                q_v2_ul_s: 0.0,
            }));
            p.on_event(&RunEvent::Lines(LinePressures {
                t_s: t,
                measured_kpa: lines_measured.then_some([1.0, -1.0, 0.5]),
                model_kpa: [1.1, -0.9, 0.6],
            }));
            if i % 120 == 119 {
                p.on_event(&RunEvent::CycleQav(CycleQav {
                    t_s: t,
                    cycle_index: i / 120,
                    t_start_s: t - 1.2,
                    t_end_s: t,
                    samples: 120,
                    q_av_measured_ul_s: (t > 4.0).then_some(0.6),
                    q_av_balance_ul_s: None,
                    q_av_model_ul_s: 0.61,
                    residual_ul_s: None,
                }));
            }
        }
        p
    }

    #[test]
    fn the_picture_keeps_the_last_cycles_and_the_whole_run() {
        let p = picture(true);
        let first = p.recent.front().unwrap().t_s;
        let last = p.recent.back().unwrap().t_s;
        assert!((last - 59.99).abs() < 1e-9);
        assert!(last - first <= 3.0 * 1.2 + 1e-9 && last - first > 3.0 * 1.2 - 0.02);
        assert!(p.steps.iter().all(|s| s.0 >= first));
        assert_eq!(p.steps.len(), 18);
        // The envelope covers the whole run, from the first calibrated sample.
        let env = p.envelope_measured.points();
        assert!(env.first().unwrap().0 < 4.2 && env.last().unwrap().0 > 59.0);
        assert_eq!(p.envelope_measured.bin_s(), 1.2, "a bin per cycle");
        assert_eq!(p.cycles.len(), 50);
    }

    /// A run's per-cycle Q_av whose balance starts far off (its first estimates from a few
    /// readings), as the simulated balance's does.
    fn picture_with_balance_start(cycles: u32) -> RunPicture {
        use pumpbench_host_core::topics::CycleQav;
        let mut p = RunPicture::new(1.2);
        for i in 0..cycles {
            let t = 1.2 * f64::from(i + 2);
            let wobble = 0.01 * (f64::from(i) * 1.7).sin();
            let balance = match i {
                0 => 0.930,
                1 => 0.659,
                _ => 0.604 + 0.5 * wobble,
            };
            p.on_event(&RunEvent::CycleQav(CycleQav {
                t_s: t,
                cycle_index: i + 1,
                t_start_s: t - 1.2,
                t_end_s: t,
                samples: 1200,
                q_av_measured_ul_s: (i >= 2).then_some(0.6 + wobble),
                q_av_balance_ul_s: Some(balance),
                q_av_model_ul_s: 0.602,
                residual_ul_s: None,
            }));
        }
        p
    }

    #[test]
    fn the_q_av_panel_marks_what_lies_beyond_it() {
        for cycles in [23, 500, 6000] {
            let p = picture_with_balance_start(cycles);
            let y = qav_range(&p);
            // The rest is not flattened by the first estimate: the panel is less than half
            // as high as the span from the rest to it, and the first estimate lies above it.
            assert!(
                y.end - y.start < 0.5 * (0.930 - 0.59),
                "{cycles} cycles: {y:?}"
            );
            assert!(y.end < 0.930, "{cycles} cycles: {y:?}");
            let marks = qav_beyond(&p, &y);
            // Each value beyond the panel is at or inside a mark's value, on its side.
            for c in &p.cycles {
                for v in [c.measured_ul_s, c.model_ul_s, c.balance_ul_s] {
                    if v.is_finite() && !y.contains(&v) {
                        let above = v >= y.end;
                        assert!(
                            marks.iter().any(|m| m.above == above
                                && if above {
                                    m.value_ul_s >= v
                                } else {
                                    m.value_ul_s <= v
                                }),
                            "{cycles} cycles: {v} beyond {y:?} is not marked: {marks:?}"
                        );
                    }
                }
            }
            // No two arrows on one side overlap.
            let t_end = p.cycles.last().unwrap().t_s;
            for a in &marks {
                for b in &marks {
                    assert!(
                        std::ptr::eq(a, b)
                            || a.above != b.above
                            || (a.t_s - b.t_s).abs() > 0.03 * t_end,
                        "{cycles} cycles: overlapping marks {a:?} {b:?}"
                    );
                }
            }
            if cycles < 300 {
                // One cycle a point: the first estimate itself is marked, in the balance's
                // colour, and nothing of the measured or the model is.
                assert_eq!(marks.len(), 1, "{marks:?}");
                assert!(marks[0].above && marks[0].value_ul_s == 0.930);
                assert_eq!(marks[0].color, BALANCE);
            }
        }
        // A picture whose values all fit marks nothing.
        let fits = picture(false);
        assert!(qav_beyond(&fits, &qav_range(&fits)).is_empty());
        // Drawn: the arrow's value and the caption's note.
        let path = std::env::temp_dir().join(format!(
            "pumpbench-run-figure-beyond-{}.svg",
            std::process::id()
        ));
        draw_run(&path, "run.mcap", &picture_with_balance_start(23), true).unwrap();
        let text = std::fs::read_to_string(&path).unwrap();
        let _ = std::fs::remove_file(&path);
        assert!(text.contains("beyond the panel"), "no note in the caption");
        assert!(
            text.contains("fill=\"#2CA02C\">\n0.930\n</text>"),
            "the value at the arrow, in the balance's colour"
        );
    }

    #[test]
    fn every_legend_label_fits_the_side_panel() {
        // The side panel is 300 px wide, a label starts 60 px in, and 18 px sans-serif
        // takes up to about 8.5 px a character: 28 characters fit (a longer label was cut
        // off at the picture's edge).
        for p in [picture(false), picture(true)] {
            for (label, _, _) in run_legend(&p) {
                assert!(label.chars().count() <= 28, "{label:?} is cut off");
            }
        }
    }

    #[test]
    fn the_run_legend_lists_only_what_is_drawn() {
        let labels =
            |p: &RunPicture| -> Vec<String> { run_legend(p).into_iter().map(|e| e.0).collect() };
        let without = labels(&picture(false));
        assert!(
            without.iter().all(|l| !l.ends_with("p, measured")),
            "{without:?}"
        );
        assert_eq!(
            without.iter().filter(|l| l.ends_with("p, model")).count(),
            3
        );
        assert!(
            without.iter().all(|l| !l.contains("balance")),
            "{without:?}"
        );
        let with = labels(&picture(true));
        assert_eq!(
            with.iter().filter(|l| l.ends_with("p, measured")).count(),
            3
        );
        let path =
            std::env::temp_dir().join(format!("pumpbench-run-figure-{}.svg", std::process::id()));
        draw_run(
            &path,
            "run.mcap: pump III, p0 = 50 kPa, f = 5 Hz",
            &picture(false),
            true,
        )
        .unwrap();
        let text = std::fs::read_to_string(&path).unwrap();
        let _ = std::fs::remove_file(&path);
        assert!(text.contains("run.mcap: pump III"));
        assert!(text.contains("last 3 cycles") && text.contains("whole run"));
        assert!(text.contains("2 V1+V2"), "the steps are labelled");
        assert!(!text.contains("line V1 p, measured"));
        assert!(
            !text.contains(">-0<") && !text.contains(">-0.0<"),
            "a -0 tick"
        );
    }
}
