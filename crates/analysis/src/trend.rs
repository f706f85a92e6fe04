//! Drift over hours (`pumpbench plot --trend`, issue 13): the per-cycle Q_av of
//! `/cycle/qav` (measured from ΔP and modelled) against run time, their residual, and the
//! balance's rolling slope (the least-squares slope of `/balance/reading` mass over a
//! trailing window ÷ the water density).
//!
//! A recording made before `/cycle/qav` existed has its per-cycle records recomputed by
//! replaying its inputs through the host core (as `replay` does).

use pumpbench_host_core::{
    core::{CoreConfig, CoreError, HostCore},
    events::{At, EventSink, RunEvent},
    topics::{BalanceReading, CycleQav, LinkGap, Topic},
};
use pumpbench_model::constants::M3_PER_UL;
use pumpbench_record::{
    inputs::{feed, CoreInput},
    reader::RecordedMessage,
};

/// Default trailing window of the balance's rolling slope, s.
pub const DEFAULT_WINDOW_S: f64 = 60.0;
/// Most points a curve of the trend figure holds; longer series are averaged in bins of
/// consecutive cycles (or evaluated at spaced readings).
pub const MAX_POINTS: usize = 5000;

/// What the trend figure is made from.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct TrendData {
    /// The per-cycle records, in run-time order.
    pub cycles: Vec<CycleQav>,
    /// Balance readings: (run time s, mass kg).
    pub balance: Vec<(f64, f64)>,
    /// Gaps: (run time of the last sample before, run time of the restart), s.
    pub gaps: Vec<(f64, f64)>,
    /// Whether `cycles` were recomputed by a replay (the recording has no `/cycle/qav`).
    pub recomputed: bool,
}

/// The per-cycle records, balance readings and gaps of a recording's messages (messages
/// that do not decode, or hold values that are not finite, are left out and counted).
pub fn from_messages(messages: &[RecordedMessage]) -> (TrendData, u64) {
    let mut out = TrendData::default();
    let mut refused = 0u64;
    for m in messages {
        take(&mut out, &mut refused, m);
    }
    sort(&mut out);
    (out, refused)
}

fn sort(out: &mut TrendData) {
    out.cycles.sort_by(|a, b| a.t_end_s.total_cmp(&b.t_end_s));
    out.balance.sort_by(|a, b| a.0.total_cmp(&b.0));
}

/// Keeps what the trend needs of one message.
fn take(out: &mut TrendData, refused: &mut u64, m: &RecordedMessage) {
    let path = std::path::Path::new("");
    match m.topic() {
        Some(Topic::CycleQav) => match m.decode::<CycleQav>(path) {
            Ok(c) if c.t_start_s.is_finite() && c.t_end_s.is_finite() => out.cycles.push(c),
            _ => *refused += 1,
        },
        Some(Topic::BalanceReading) => match m.decode::<BalanceReading>(path) {
            Ok(r) if r.t_s.is_finite() && r.mass_g.is_finite() => {
                out.balance.push((r.t_s, r.mass_g * 1e-3))
            }
            _ => *refused += 1,
        },
        Some(Topic::LinkGap) => match m.decode::<LinkGap>(path) {
            Ok(g) if g.event == LinkGap::RESUMED && g.t_s.is_finite() => {
                if g.t_lost_s.is_finite() {
                    out.gaps.push((g.t_lost_s, g.t_s));
                }
            }
            Ok(_) => {}
            Err(_) => *refused += 1,
        },
        _ => {}
    }
}

/// What [`read_run`] found in a run's files.
#[derive(Debug, Clone, Default)]
pub struct TrendRead {
    /// The per-cycle records, balance readings and gaps.
    pub data: TrendData,
    /// Part 0's `run_config` metadata.
    pub run_config: Option<std::collections::BTreeMap<String, String>>,
    /// Messages on those topics that did not decode or held values that are not finite.
    pub refused: u64,
    /// Whether a file was damaged or unfinished (what was intact is used).
    pub damaged: bool,
    /// The warning of each damaged or unfinished file, as `replay` gives it.
    pub warnings: Vec<String>,
}

/// Reads the `/cycle/qav`, `/balance/reading` and `/link/gap` messages of one run (one
/// file, or every part of a split recording: the set is checked first) as a stream,
/// decoding them as they come: memory is what the figure needs (one record per cycle and
/// per balance reading, about 100 bytes a cycle), not the recording's size; every intact
/// chunk of a damaged or unfinished file is used.
pub fn read_run(paths: &[std::path::PathBuf]) -> Result<TrendRead, pumpbench_record::ReadError> {
    use pumpbench_record::{salvage::ReadLimits, stream::RunStream};
    let mut stream = RunStream::open(paths, &ReadLimits::default())?;
    let mut out = TrendRead {
        run_config: stream
            .metadata()
            .get(pumpbench_record::METADATA_RUN_CONFIG)
            .cloned(),
        ..TrendRead::default()
    };
    while let Some(m) = stream.next_message()? {
        take(&mut out.data, &mut out.refused, &m);
    }
    sort(&mut out.data);
    let start = out
        .run_config
        .as_ref()
        .and_then(|rc| rc.get("start_time_unix_ns"))
        .and_then(|s| s.parse().ok())
        .unwrap_or(0u64);
    for (p, d, kept) in stream.damaged_parts() {
        out.damaged = true;
        out.warnings.push(
            pumpbench_record::inputs::DamageReport::from_damage(&d, start)
                .warning(&p.display().to_string(), kept as usize),
        );
    }
    Ok(out)
}

/// Keeps the `/cycle/qav` records a core emits.
#[derive(Debug, Default)]
struct CycleSink(Vec<CycleQav>);

impl EventSink for CycleSink {
    fn emit(&mut self, _at: At, ev: RunEvent) {
        if let RunEvent::CycleQav(c) = ev {
            self.0.push(c);
        }
    }
}

/// The per-cycle records a replay of `inputs` through the host core gives (for a
/// recording made before `/cycle/qav` existed).
pub fn replay_cycles(cfg: &CoreConfig, inputs: &[CoreInput]) -> Result<Vec<CycleQav>, CoreError> {
    let mut core = HostCore::new(cfg.clone())?;
    let mut sink = CycleSink::default();
    feed(&mut core, inputs, &mut sink)?;
    Ok(sink.0)
}

/// As [`replay_cycles`], over inputs as they come (a recording's stream).
pub fn replay_cycles_stream(
    cfg: &CoreConfig,
    inputs: &mut dyn Iterator<Item = Result<CoreInput, pumpbench_record::inputs::LoadError>>,
) -> Result<Vec<CycleQav>, pumpbench_record::inputs::LoadError> {
    let mut core = HostCore::new(cfg.clone())?;
    let mut sink = CycleSink::default();
    for (i, input) in inputs.enumerate() {
        let input = input?;
        pumpbench_record::inputs::feed_one(&mut core, &input, &mut sink).map_err(|e| {
            CoreError::At {
                input: pumpbench_record::inputs::describe(i, &input),
                source: Box::new(e),
            }
        })?;
    }
    Ok(sink.0)
}

/// Least-squares line through `points`: (slope, value at the mean x, mean x); None with
/// fewer than two distinct x.
pub fn least_squares(points: &[(f64, f64)]) -> Option<(f64, f64, f64)> {
    let pts: Vec<(f64, f64)> = points
        .iter()
        .copied()
        .filter(|(x, y)| x.is_finite() && y.is_finite())
        .collect();
    if pts.len() < 2 {
        return None;
    }
    let n = pts.len() as f64;
    let mx = pts.iter().map(|p| p.0).sum::<f64>() / n;
    let my = pts.iter().map(|p| p.1).sum::<f64>() / n;
    let (mut sxx, mut sxy) = (0.0, 0.0);
    for (x, y) in &pts {
        sxx += (x - mx) * (x - mx);
        sxy += (x - mx) * (y - my);
    }
    (sxx > 0.0).then(|| (sxy / sxx, my, mx))
}

/// The shortest span of run time over which the residuals give a trend, s: below it a
/// slope "per h" extrapolates a few cycles' noise.
pub const MIN_TREND_SPAN_S: f64 = 300.0;
/// The fewest cycles with a residual that give a trend.
pub const MIN_TREND_CYCLES: usize = 20;

/// The residual's least-squares line over run time.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ResidualTrend {
    /// Slope, µL/s per s.
    pub slope_ul_s_per_s: f64,
    /// The line's value at `mean_t_s`, µL/s.
    pub mean_ul_s: f64,
    /// The residuals' mean run time, s.
    pub mean_t_s: f64,
    /// The first residual's run time, s.
    pub t_from_s: f64,
    /// The last residual's run time, s.
    pub t_to_s: f64,
}

impl ResidualTrend {
    /// The line's value at run time `t_s`, µL/s.
    pub fn at(&self, t_s: f64) -> f64 {
        self.mean_ul_s + self.slope_ul_s_per_s * (t_s - self.mean_t_s)
    }
}

/// Why no trend is given.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum NoTrend {
    /// Too few cycles with a residual.
    #[error("{cycles} cycles with a residual; a trend needs at least {MIN_TREND_CYCLES}")]
    FewCycles {
        /// Cycles with a residual.
        cycles: usize,
    },
    /// The residuals span too little run time.
    #[error(
        "the residuals span {span_s:.1} s of run time; a trend needs at least {MIN_TREND_SPAN_S} s"
    )]
    ShortSpan {
        /// Their span, s.
        span_s: f64,
    },
}

/// The residual's least-squares line over `(run time s, residual µL/s)` points, when they
/// are at least [`MIN_TREND_CYCLES`] over at least [`MIN_TREND_SPAN_S`] (non-finite points
/// left out).
pub fn residual_trend(points: &[(f64, f64)]) -> Result<ResidualTrend, NoTrend> {
    let pts: Vec<(f64, f64)> = points
        .iter()
        .copied()
        .filter(|(x, y)| x.is_finite() && y.is_finite())
        .collect();
    if pts.len() < MIN_TREND_CYCLES {
        return Err(NoTrend::FewCycles { cycles: pts.len() });
    }
    let t_from_s = pts.iter().map(|p| p.0).fold(f64::INFINITY, f64::min);
    let t_to_s = pts.iter().map(|p| p.0).fold(f64::NEG_INFINITY, f64::max);
    let span_s = t_to_s - t_from_s;
    if span_s < MIN_TREND_SPAN_S {
        return Err(NoTrend::ShortSpan { span_s });
    }
    let (slope_ul_s_per_s, mean_ul_s, mean_t_s) =
        least_squares(&pts).ok_or(NoTrend::ShortSpan { span_s })?;
    Ok(ResidualTrend {
        slope_ul_s_per_s,
        mean_ul_s,
        mean_t_s,
        t_from_s,
        t_to_s,
    })
}

/// The residual's least-squares slope over run time, µL/s per s (None: fewer than two
/// cycles with a residual).
pub fn residual_slope_ul_s_per_s(cycles: &[CycleQav]) -> Option<f64> {
    let pts: Vec<(f64, f64)> = cycles
        .iter()
        .filter_map(|c| {
            c.residual_ul_s
                .map(|r| (0.5 * (c.t_start_s + c.t_end_s), r))
        })
        .collect();
    least_squares(&pts).map(|(s, _, _)| s)
}

/// The balance's rolling Q_av: at spaced reading times t (at most [`MAX_POINTS`] of them),
/// the least-squares slope of mass over the readings in the trailing window (t − `window_s`,
/// t] ÷ `density_kg_m3`, µL/s. A window that overlaps a gap, holds fewer than three
/// readings or spans less than half the window is left out.
pub fn rolling_balance_ul_s(
    readings: &[(f64, f64)],
    gaps: &[(f64, f64)],
    window_s: f64,
    density_kg_m3: f64,
) -> Vec<(f64, f64)> {
    let mut out = Vec::new();
    let positive = |v: f64| v.is_finite() && v > 0.0;
    if readings.is_empty() || !positive(window_s) || !positive(density_kg_m3) {
        return out;
    }
    let span = readings[readings.len() - 1].0 - readings[0].0;
    let stride_s = (span / MAX_POINTS as f64).max(0.0);
    let mut start = 0usize;
    let mut last_t = f64::NEG_INFINITY;
    for i in 0..readings.len() {
        let t = readings[i].0;
        while start < i && readings[start].0 <= t - window_s {
            start += 1;
        }
        if t < last_t + stride_s {
            continue;
        }
        let w = &readings[start..=i];
        let from = t - window_s;
        if w.len() < 3
            || t - w[0].0 < 0.5 * window_s
            || gaps.iter().any(|&(a, b)| a < t && b > from)
        {
            continue;
        }
        if let Some((slope_kg_s, _, _)) = least_squares(w) {
            out.push((t, slope_kg_s / density_kg_m3 / M3_PER_UL));
            last_t = t;
        }
    }
    out
}

/// One curve point of the per-cycle series: run time of the cycle's middle, s, and the
/// four values (NaN where absent); a NaN row breaks the curve (a gap between cycles).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CyclePoint {
    /// Run time, s.
    pub t_s: f64,
    /// Q_av measured, µL/s.
    pub measured_ul_s: f64,
    /// Q_av of the model, µL/s.
    pub model_ul_s: f64,
    /// The balance's Q_av so far, µL/s.
    pub balance_ul_s: f64,
    /// Measured − model, µL/s.
    pub residual_ul_s: f64,
}

/// The per-cycle series as curve points: consecutive cycles averaged in bins so that at
/// most about [`MAX_POINTS`] remain; a break (a NaN row) wherever a cycle does not start
/// where the one before it ended.
pub fn cycle_points(cycles: &[CycleQav]) -> Vec<CyclePoint> {
    let per_bin = cycles.len().div_ceil(MAX_POINTS).max(1);
    let mut out = Vec::new();
    let mut bin: Vec<&CycleQav> = Vec::new();
    let nan = f64::NAN;
    let flush = |bin: &mut Vec<&CycleQav>, out: &mut Vec<CyclePoint>| {
        if bin.is_empty() {
            return;
        }
        let mean = |f: &dyn Fn(&CycleQav) -> Option<f64>| {
            let v: Vec<f64> = bin.iter().filter_map(|c| f(c)).collect();
            if v.len() == bin.len() {
                v.iter().sum::<f64>() / v.len() as f64
            } else {
                f64::NAN
            }
        };
        out.push(CyclePoint {
            t_s: mean(&|c| Some(0.5 * (c.t_start_s + c.t_end_s))),
            measured_ul_s: mean(&|c| c.q_av_measured_ul_s),
            model_ul_s: mean(&|c| Some(c.q_av_model_ul_s)),
            balance_ul_s: mean(&|c| c.q_av_balance_ul_s),
            residual_ul_s: mean(&|c| c.residual_ul_s),
        });
        bin.clear();
    };
    let mut prev_end: Option<f64> = None;
    for c in cycles {
        let period = c.t_end_s - c.t_start_s;
        let joined = prev_end.is_none_or(|e| (c.t_start_s - e).abs() <= 0.01 * period.abs());
        if !joined || bin.len() >= per_bin {
            flush(&mut bin, &mut out);
        }
        if !joined {
            out.push(CyclePoint {
                t_s: nan,
                measured_ul_s: nan,
                model_ul_s: nan,
                balance_ul_s: nan,
                residual_ul_s: nan,
            });
        }
        bin.push(c);
        prev_end = Some(c.t_end_s);
    }
    flush(&mut bin, &mut out);
    out
}

/// The time axis for a run of `span_s`: its unit's name and seconds per unit (h from 2 h,
/// min from 2 min, else s).
pub fn time_unit(span_s: f64) -> (&'static str, f64) {
    if span_s >= 7200.0 {
        ("h", 3600.0)
    } else if span_s >= 120.0 {
        ("min", 60.0)
    } else {
        ("s", 1.0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cycle(i: u32, t0: f64, measured: Option<f64>, model: f64) -> CycleQav {
        CycleQav {
            t_s: t0 + 1.0,
            cycle_index: i,
            t_start_s: t0,
            t_end_s: t0 + 1.0,
            samples: 100,
            q_av_measured_ul_s: measured,
            q_av_balance_ul_s: Some(0.3),
            q_av_model_ul_s: model,
            residual_ul_s: measured.map(|m| m - model),
        }
    }

    #[test]
    fn the_rolling_slope_is_the_mass_rate_over_the_density() {
        // 0.5 µL/s of water at 998.2 kg/m³, read at 5 Hz for 10 min, a 20 s gap at 300 s.
        let rho = 998.2;
        let q_m3_s = 0.5 * M3_PER_UL;
        let mut readings = Vec::new();
        for k in 0..3000 {
            let t = k as f64 * 0.2;
            if (300.0..320.0).contains(&t) {
                continue;
            }
            let pumping = if t >= 320.0 { t - 20.0 } else { t };
            readings.push((t, 1e-3 + rho * q_m3_s * pumping));
        }
        let gaps = [(299.8, 320.0)];
        let s = rolling_balance_ul_s(&readings, &gaps, 60.0, rho);
        assert!(s.len() > 400, "{}", s.len());
        for (t, q) in &s {
            assert!((q - 0.5).abs() < 1e-6, "{t}: {q}");
            assert!(!(*t > 299.8 && *t - 60.0 < 320.0), "{t}: overlaps the gap");
            assert!(*t >= 30.0, "{t}: less than half a window");
        }
        assert!(rolling_balance_ul_s(&readings, &[], 0.0, rho).is_empty());
    }

    #[test]
    fn the_residual_slope_and_the_points_follow_the_cycles() {
        let cycles: Vec<CycleQav> = (0..50)
            .map(|i| {
                let t0 = f64::from(i) + if i >= 30 { 5.0 } else { 0.0 };
                cycle(i, t0, Some(0.3 + 1e-3 * t0), 0.3)
            })
            .collect();
        let s = residual_slope_ul_s_per_s(&cycles).unwrap();
        assert!((s - 1e-3).abs() < 1e-12, "{s}");
        let p = cycle_points(&cycles);
        assert_eq!(p.len(), 51, "one break at the gap");
        assert!(p[30].t_s.is_nan() && (p[31].t_s - 35.5).abs() < 1e-12);
        let none = [cycle(0, 0.0, None, 0.3), cycle(1, 1.0, None, 0.3)];
        assert_eq!(residual_slope_ul_s_per_s(&none), None);
        assert!(cycle_points(&none)[0].measured_ul_s.is_nan());
        assert_eq!(time_unit(86_400.0).0, "h");
        assert_eq!(time_unit(600.0).0, "min");
        assert_eq!(time_unit(30.0).0, "s");
    }

    #[test]
    fn long_series_are_averaged_in_bins() {
        let cycles: Vec<CycleQav> = (0..12_000)
            .map(|i| cycle(i, f64::from(i), Some(1.0), 0.5))
            .collect();
        let p = cycle_points(&cycles);
        assert!(
            p.len() <= MAX_POINTS && p.len() >= MAX_POINTS / 2,
            "{}",
            p.len()
        );
        assert!(p.iter().all(|c| c.residual_ul_s == 0.5));
    }

    #[test]
    fn a_trend_needs_cycles_over_five_minutes() {
        // 12 s of cycles (the run of the issue): refused, whatever the slope.
        let short: Vec<(f64, f64)> = (0..30)
            .map(|i| (0.4 * f64::from(i), f64::from(i)))
            .collect();
        assert!(matches!(
            residual_trend(&short),
            Err(NoTrend::ShortSpan { span_s }) if (span_s - 11.6).abs() < 1e-9
        ));
        let few: Vec<(f64, f64)> = (0..5).map(|i| (1000.0 * f64::from(i), 0.0)).collect();
        assert_eq!(residual_trend(&few), Err(NoTrend::FewCycles { cycles: 5 }));
        // An hour with a slope of 1e-4 µL/s per s from t = 100 s: found, over the data's span.
        let long: Vec<(f64, f64)> = (0..100)
            .map(|i| {
                let t = 100.0 + 36.0 * f64::from(i);
                (t, 0.01 + 1e-4 * t)
            })
            .collect();
        let t = residual_trend(&long).unwrap();
        assert!((t.slope_ul_s_per_s - 1e-4).abs() < 1e-12);
        assert_eq!((t.t_from_s, t.t_to_s), (100.0, 100.0 + 36.0 * 99.0));
        assert!((t.at(1000.0) - 0.11).abs() < 1e-9);
    }
}
