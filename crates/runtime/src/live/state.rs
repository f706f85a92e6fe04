//! What the live page shows, as a sans-IO state: events in, JSON frames out.
//!
//! [`LiveState::on_event`] takes the run's events (already on the run's time base) and
//! keeps, in bounded buffers, the last window of decimated rows (ΔP, Q measured, Q model,
//! the line pressures), the step edges in that window, the folded cycles (the current one
//! and the mean ± spread of the last steady ones), the latest figures and the last log
//! lines. [`LiveState::take_frame`] drains what is new as one `points` frame;
//! [`LiveState::snapshot`] is everything a viewer that connects late needs. It never reads
//! a clock: the caller passes the wall-clock time an event arrived, for the page's latency
//! figure.

use pumpbench_host_core::events::{LogLevel, RunEvent};
use serde::Serialize;
use serde_json::{json, Value};
use std::collections::VecDeque;

/// Bins of one folded cycle at the most (fewer when the rate gives fewer rows a cycle).
pub const CYCLE_BINS: usize = 120;
/// Steady cycles the mean ± spread is taken over.
pub const CYCLES_KEPT: usize = 10;
/// Log lines kept for a late viewer.
pub const LOG_LINES_KEPT: usize = 200;

/// The live view's settings.
#[derive(Debug, Clone, PartialEq)]
pub struct ViewSettings {
    /// Rows per second sent to the page (decimated from the core's 100 Hz), Hz.
    pub rate_hz: f64,
    /// The scrolling window, s.
    pub window_s: f64,
    /// Steps in a cycle.
    pub steps: usize,
    /// Step rate f, Hz (a step lasts 1/f).
    pub freq_hz: f64,
    /// `run` or `replay`.
    pub mode: &'static str,
    /// Whether the page offers Stop, Vent and notes.
    pub control: bool,
    /// A title (the recording's name).
    pub title: String,
}

impl ViewSettings {
    /// Rows the window holds at most.
    pub fn capacity(&self) -> usize {
        (self.rate_hz * self.window_s).ceil().max(1.0) as usize + 1
    }

    /// Bins of a folded cycle: one a row, from 12 to [`CYCLE_BINS`].
    pub fn cycle_bins(&self) -> usize {
        let rows = self.rate_hz * self.steps.max(1) as f64 / self.freq_hz.max(1e-9);
        (rows.floor() as usize).clamp(12, CYCLE_BINS)
    }
}

/// One decimated row.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Row {
    /// Run time, s.
    pub t: f64,
    /// ΔP, Pa.
    pub dp: f64,
    /// Q measured, µL/s (NaN until calibrated).
    pub qm: f64,
    /// Q model (outlet), µL/s.
    pub qo: f64,
    /// Measured line pressures [V1, C, V2], kPa (NaN where not fitted).
    pub pm: [f64; 3],
    /// Modelled line pressures, kPa.
    pub pmod: [f64; 3],
    /// Wall clock when the row's first event reached the live view, ms since 1970.
    pub arrived_ms: f64,
}

impl Row {
    fn new(t: f64, arrived_ms: f64) -> Self {
        Row {
            t,
            dp: f64::NAN,
            qm: f64::NAN,
            qo: f64::NAN,
            pm: [f64::NAN; 3],
            pmod: [f64::NAN; 3],
            arrived_ms,
        }
    }
}

/// A step edge.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Edge {
    /// Run time, s.
    pub t: f64,
    /// Step index, 0-based.
    pub step: u8,
    /// Cycle index.
    pub cycle: u32,
    /// Line codes [V1, C, V2]: 0 low, 1 high, 2 vented.
    pub lines: [u8; 3],
}

/// One folded cycle being filled.
#[derive(Debug, Clone)]
struct Fold {
    start_s: f64,
    cycle: u32,
    qm: Vec<f64>,
    qo: Vec<f64>,
    clean: bool,
}

impl Fold {
    fn new(start_s: f64, cycle: u32, bins: usize) -> Self {
        Fold {
            start_s,
            cycle,
            qm: vec![f64::NAN; bins],
            qo: vec![f64::NAN; bins],
            clean: true,
        }
    }
    fn filled(&self) -> usize {
        self.qm.iter().filter(|v| v.is_finite()).count()
    }
}

/// The live view's state.
#[derive(Debug)]
pub struct LiveState {
    cfg: ViewSettings,
    rows: VecDeque<Row>,
    /// Rows not yet sent.
    fresh: usize,
    open: Option<Row>,
    next_keep_s: f64,
    edges: VecDeque<Edge>,
    fresh_edges: Vec<Edge>,
    fold: Option<Fold>,
    steady: VecDeque<Fold>,
    overlay: Option<Value>,
    status: Value,
    logs: VecDeque<Value>,
    /// The experiment plan's segment that runs (null: a single run).
    plan_segment: Value,
    /// Rows made since the start (not only those in the window).
    pub rows_total: u64,
}

fn finite_or_nan(v: Option<f64>) -> f64 {
    v.filter(|x| x.is_finite()).unwrap_or(f64::NAN)
}

fn level_name(l: LogLevel) -> &'static str {
    match l {
        LogLevel::Debug => "debug",
        LogLevel::Info => "info",
        LogLevel::Warning => "warning",
        LogLevel::Error => "error",
    }
}

impl LiveState {
    /// An empty view.
    pub fn new(cfg: ViewSettings) -> Self {
        LiveState {
            rows: VecDeque::with_capacity(cfg.capacity()),
            cfg,
            fresh: 0,
            open: None,
            next_keep_s: f64::NEG_INFINITY,
            edges: VecDeque::new(),
            fresh_edges: Vec::new(),
            fold: None,
            steady: VecDeque::new(),
            overlay: None,
            status: json!({}),
            logs: VecDeque::new(),
            plan_segment: Value::Null,
            rows_total: 0,
        }
    }

    /// The settings.
    pub fn settings(&self) -> &ViewSettings {
        &self.cfg
    }

    /// Forgets the data (a replay's seek), keeping the settings.
    pub fn clear(&mut self) {
        *self = LiveState::new(self.cfg.clone());
    }

    /// Rows in the window now.
    pub fn window_len(&self) -> usize {
        self.rows.len() + usize::from(self.open.is_some())
    }

    fn cycle_s(&self) -> f64 {
        self.cfg.steps.max(1) as f64 / self.cfg.freq_hz.max(1e-9)
    }

    /// The row for time `t`: the open one, a new one if due, or none (decimated away).
    fn row_at(&mut self, t: f64, arrived_ms: f64) -> Option<&mut Row> {
        if !t.is_finite() {
            return None;
        }
        let same = self.open.as_ref().is_some_and(|r| r.t == t);
        if !same {
            if let Some(r) = self.open.take() {
                self.close(r);
            }
            if t + 1e-9 < self.next_keep_s {
                return None;
            }
            // Keep on a fixed grid so that the rate holds whatever the core's rate.
            let step = 1.0 / self.cfg.rate_hz.max(1e-3);
            self.next_keep_s = if self.next_keep_s.is_finite() && t - self.next_keep_s < step {
                self.next_keep_s + step
            } else {
                t + step
            };
            self.open = Some(Row::new(t, arrived_ms));
        }
        self.open.as_mut()
    }

    fn close(&mut self, r: Row) {
        self.fold_row(&r);
        if self.rows.len() >= self.cfg.capacity() {
            self.rows.pop_front();
        }
        // Drop rows older than the window (a replay's jump, a long gap).
        while self
            .rows
            .front()
            .is_some_and(|f| f.t < r.t - self.cfg.window_s)
        {
            self.rows.pop_front();
        }
        self.rows.push_back(r);
        self.fresh = (self.fresh + 1).min(self.rows.len());
        self.rows_total += 1;
        while self
            .edges
            .front()
            .is_some_and(|e| e.t < r.t - self.cfg.window_s)
        {
            self.edges.pop_front();
        }
    }

    fn fold_row(&mut self, r: &Row) {
        let period = self.cycle_s();
        let Some(f) = self.fold.as_mut() else { return };
        let phase = (r.t - f.start_s) / period;
        if !(0.0..1.0).contains(&phase) {
            return;
        }
        let n = f.qm.len();
        let bin = ((phase * n as f64) as usize).min(n - 1);
        f.qm[bin] = r.qm;
        f.qo[bin] = r.qo;
    }

    fn on_edge(&mut self, e: Edge) {
        // The zero reading's edges (before the origin) are not the sequence's.
        if e.t < 0.0 {
            return;
        }
        if let Some(r) = self.open.take() {
            self.close(r);
        }
        if self.edges.len() >= 4 * self.cfg.capacity() {
            self.edges.pop_front();
        }
        self.edges.push_back(e);
        if self.fresh_edges.len() < 1024 {
            self.fresh_edges.push(e);
        }
        // Only the sequence's own edges fold (not the warm-up's).
        if e.step != 0 {
            return;
        }
        let bins = self.cfg.cycle_bins();
        let done = self.fold.replace(Fold::new(e.t, e.cycle, bins));
        if let Some(f) = done {
            // Steady: not the first cycle, untouched by a gap, whole (a new edge 0 exactly
            // one period later) and mostly filled.
            let whole = (e.t - f.start_s - self.cycle_s()).abs() < 0.25 / self.cfg.freq_hz;
            if f.clean && f.cycle >= 1 && whole && f.filled() * 2 >= bins {
                if self.steady.len() >= CYCLES_KEPT {
                    self.steady.pop_front();
                }
                self.steady.push_back(f);
                self.overlay = Some(self.make_overlay());
            }
        }
    }

    /// The finite values of bin `b` over the steady cycles, of the column `col` picks.
    fn bin_values(&self, b: usize, col: fn(&Fold) -> &Vec<f64>) -> Vec<f64> {
        self.steady
            .iter()
            .filter_map(|f| col(f).get(b).copied())
            .filter(|v| v.is_finite())
            .collect()
    }

    fn make_overlay(&self) -> Value {
        let period = self.cycle_s();
        let bins = self.cfg.cycle_bins();
        let mut phase = Vec::with_capacity(bins);
        let (mut mean, mut sd, mut model) = (Vec::new(), Vec::new(), Vec::new());
        for b in 0..bins {
            phase.push((b as f64 + 0.5) / bins as f64 * period);
            let (m, s) = mean_sd(&self.bin_values(b, |f| &f.qm));
            mean.push(m);
            sd.push(s);
            model.push(mean_sd(&self.bin_values(b, |f| &f.qo)).0);
        }
        json!({
            "type": "cycle",
            "period_s": period,
            "cycles": self.steady.len(),
            "first_cycle": self.steady.front().map(|f| f.cycle),
            "last_cycle": self.steady.back().map(|f| f.cycle),
            "phase_s": phase,
            "qm_mean": mean,
            "qm_sd": sd,
            "qo_mean": model,
        })
    }

    /// One event; `arrived_ms` is the wall clock it reached the live view at (ms since
    /// 1970). Returns frames to send now (status, log lines, the cycle overlay).
    pub fn on_event(&mut self, ev: &RunEvent, arrived_ms: f64) -> Vec<Value> {
        let mut out = Vec::new();
        match ev {
            RunEvent::DeltaP(m) => {
                if let Some(r) = self.row_at(m.t_s, arrived_ms) {
                    r.dp = m.delta_p_pa;
                }
            }
            RunEvent::QMeasured(m) => {
                if let Some(r) = self.row_at(m.t_s, arrived_ms) {
                    r.qm = if m.calibrated {
                        finite_or_nan(m.q_ul_s)
                    } else {
                        f64::NAN
                    };
                }
            }
            RunEvent::ModelQ(m) => {
                if let Some(r) = self.row_at(m.t_s, arrived_ms) {
                    r.qo = m.q_out_ul_s;
                }
            }
            RunEvent::Lines(m) => {
                if let Some(r) = self.row_at(m.t_s, arrived_ms) {
                    r.pmod = m.model_kpa;
                    r.pm = m.measured_kpa.unwrap_or([f64::NAN; 3]);
                }
            }
            RunEvent::Step(s) => {
                let l = s.lines;
                let overlay_before = self.steady.len();
                let last_before = self.steady.back().map(|f| f.cycle);
                self.on_edge(Edge {
                    t: s.t_s,
                    step: s.step_index,
                    cycle: s.cycle_index,
                    lines: [l.v1_state, l.c_state, l.v2_state],
                });
                let changed = self.steady.len() != overlay_before
                    || self.steady.back().map(|f| f.cycle) != last_before;
                if changed {
                    if let Some(o) = &self.overlay {
                        out.push(o.clone());
                    }
                }
            }
            RunEvent::LinkGap(g) => {
                if let Some(f) = self.fold.as_mut() {
                    f.clean = false;
                }
                // The page breaks its curves at the gap: a row of NaN.
                if let Some(r) = self.open.take() {
                    self.close(r);
                }
                let mut r = Row::new(g.t_s, arrived_ms);
                r.t = g.t_s;
                self.close(r);
            }
            RunEvent::Log(l) => {
                let v = json!({
                    "type": "log",
                    "t_s": l.t_s,
                    "level": level_name(l.level),
                    "name": l.name,
                    "message": l.message,
                });
                if self.logs.len() >= LOG_LINES_KEPT {
                    self.logs.pop_front();
                }
                self.logs.push_back(v.clone());
                out.push(v);
            }
            RunEvent::Progress(p) => {
                let s = &p.summary;
                self.status = json!({
                    "type": "status",
                    "t_s": p.t_s,
                    "phase": p.phase.label(),
                    "duration_s": p.duration_s,
                    "link_open": p.link_open,
                    "cycles": s.cycles,
                    "samples": s.samples,
                    "dropped": s.dropped,
                    "crc_errors": s.crc_errors,
                    "gaps": s.gaps,
                    "gap_s": s.gap_s,
                    "q_av_balance_ul_s": s.q_av_balance_ul_s,
                    "q_av_balance_stderr_ul_s": s.q_av_balance_stderr_ul_s,
                    "q_av_measured_ul_s": s.q_av_measured_ul_s,
                    "q_av_model_ul_s": s.q_av_model_ul_s,
                    "q_rms_diff_ul_s": s.q_rms_diff_ul_s,
                    "rows_total": self.rows_total,
                    "plan_segment": self.plan_segment,
                });
                out.push(self.status.clone());
            }
            RunEvent::Phase(p) => {
                if let Value::Object(m) = &mut self.status {
                    m.insert("phase".into(), json!(p.phase.label()));
                    m.insert("type".into(), json!("status"));
                }
                out.push(json!({"type": "phase", "t_s": p.t_s, "phase": p.phase.label()}));
            }
            RunEvent::LinkStats(s) => {
                out.push(json!({
                    "type": "link",
                    "t_s": s.t_s,
                    "messages": s.messages,
                    "crc_errors": s.crc_errors,
                    "decode_errors": s.decode_errors,
                    "recorder_dropped": s.dropped,
                }));
            }
            RunEvent::PlanSegment(g) => {
                self.plan_segment = json!({
                    "index": g.index,
                    "count": g.count,
                    "p0_kpa": g.p0_kpa,
                    "f_hz": g.f_hz,
                    "t_start_s": g.t_start_s,
                    "t_end_s": g.t_end_s,
                });
                if let Value::Object(m) = &mut self.status {
                    m.insert("plan_segment".into(), self.plan_segment.clone());
                }
                out.push(
                    json!({"type": "plan_segment", "t_s": g.t_s, "segment": self.plan_segment}),
                );
            }
            RunEvent::Summary(s) => {
                out.push(json!({
                    "type": "summary",
                    "t_s": s.t_s,
                    "outcome": s.outcome,
                    "cycles": s.cycles_completed,
                    "duration_s": s.duration_s,
                }));
            }
            _ => {}
        }
        out
    }

    /// The rows and edges not sent yet, as one `points` frame (None: nothing new).
    pub fn take_frame(&mut self) -> Option<Value> {
        if self.fresh == 0 && self.fresh_edges.is_empty() {
            return None;
        }
        let start = self.rows.len() - self.fresh;
        let v = rows_json(self.rows.range(start..), &self.fresh_edges, false);
        self.fresh = 0;
        self.fresh_edges.clear();
        Some(v)
    }

    /// Everything a viewer that connects now needs: the settings, the window, the
    /// overlay, the figures and the log.
    pub fn snapshot(&self, extra: Value) -> Value {
        let edges: Vec<Edge> = self.edges.iter().copied().collect();
        self.snapshot_of(extra, rows_json(self.rows.iter(), &edges, true))
    }

    /// The snapshot with `points` as given.
    fn snapshot_of(&self, extra: Value, points: Value) -> Value {
        let mut v = json!({
            "type": "snapshot",
            "mode": self.cfg.mode,
            "title": self.cfg.title,
            "control": self.cfg.control,
            "rate_hz": self.cfg.rate_hz,
            "window_s": self.cfg.window_s,
            "steps": self.cfg.steps,
            "freq_hz": self.cfg.freq_hz,
            "cycle_s": self.cycle_s(),
            "points": points,
            "cycle": self.overlay,
            "status": self.status,
            "logs": self.logs.iter().collect::<Vec<_>>(),
        });
        if let (Value::Object(m), Value::Object(x)) = (&mut v, extra) {
            m.extend(x);
        }
        v
    }
}

/// Rows at most in one frame of a viewer's snapshot: a longer window is sent as the
/// snapshot and then `points` frames marked `"snapshot": true`, so that no frame (and no
/// viewer's send buffer) holds the whole window (600 s at 100 rows/s: 60,000 rows,
/// about 9.7 MB of JSON in one frame; 2,000 rows are about 330 kB).
pub const SNAPSHOT_PART_ROWS: usize = 2000;

/// Where a viewer's snapshot has got to (see [`SNAPSHOT_PART_ROWS`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SnapshotCursor {
    /// Rows and edges up to this run time were sent, s.
    sent_t: f64,
    /// The last row in the window when the viewer joined, s.
    end_t: f64,
    /// The last edge then, s.
    edges_end_t: f64,
    done: bool,
}

impl LiveState {
    /// The snapshot with at most `max_rows` rows (the oldest), and a cursor for the rest
    /// (`None`: it is whole). See [`LiveState::snapshot_next`].
    pub fn snapshot_first(&self, extra: Value, max_rows: usize) -> (Value, Option<SnapshotCursor>) {
        let max_rows = max_rows.max(1);
        let n = self.rows.len();
        if n <= max_rows {
            return (self.snapshot(extra), None);
        }
        let last_t = self.rows[max_rows - 1].t;
        let edges: Vec<Edge> = self
            .edges
            .iter()
            .filter(|e| e.t <= last_t)
            .copied()
            .collect();
        let v = self.snapshot_of(extra, rows_json(self.rows.range(..max_rows), &edges, true));
        let cur = SnapshotCursor {
            sent_t: last_t,
            end_t: self.rows[n - 1].t,
            edges_end_t: self.edges.back().map_or(f64::NEG_INFINITY, |e| e.t),
            done: false,
        };
        (v, Some(cur))
    }

    /// The next part of a viewer's snapshot: a `points` frame marked `"snapshot": true`
    /// with at most `max_rows` rows after the last part; `None` when all is sent. Rows
    /// that scrolled out of the window meanwhile are not sent.
    pub fn snapshot_next(&self, cur: &mut SnapshotCursor, max_rows: usize) -> Option<Value> {
        if cur.done {
            return None;
        }
        let start = self.rows.partition_point(|r| r.t <= cur.sent_t);
        let stop = self.rows.partition_point(|r| r.t <= cur.end_t).max(start);
        let last = (start + max_rows.max(1)).min(stop);
        let done = last >= stop;
        let upto = if done {
            cur.end_t.max(cur.edges_end_t)
        } else {
            self.rows[last - 1].t
        };
        let edges: Vec<Edge> = self
            .edges
            .iter()
            .filter(|e| e.t > cur.sent_t && e.t <= upto)
            .copied()
            .collect();
        cur.sent_t = upto;
        cur.done = done;
        if start >= last && edges.is_empty() {
            return None;
        }
        Some(rows_json(self.rows.range(start..last), &edges, true))
    }
}

fn rows_json<'a>(rows: impl Iterator<Item = &'a Row>, edges: &[Edge], snapshot: bool) -> Value {
    let mut c: [Vec<f64>; 11] = Default::default();
    for r in rows {
        let vals = [
            r.t,
            r.dp,
            r.qm,
            r.qo,
            r.pm[0],
            r.pm[1],
            r.pm[2],
            r.pmod[0],
            r.pmod[1],
            r.pmod[2],
            r.arrived_ms,
        ];
        for (col, v) in c.iter_mut().zip(vals) {
            col.push(v);
        }
    }
    let [t, dp, qm, qo, pm0, pm1, pm2, pd0, pd1, pd2, arr] = c;
    json!({
        "type": "points",
        "snapshot": snapshot,
        "t": t, "dp": dp, "qm": qm, "qo": qo,
        "pm": [pm0, pm1, pm2],
        "pmod": [pd0, pd1, pd2],
        "arrived_ms": arr,
        "edges": edges,
    })
}

fn mean_sd(v: &[f64]) -> (f64, f64) {
    if v.is_empty() {
        return (f64::NAN, f64::NAN);
    }
    let n = v.len() as f64;
    let m = v.iter().sum::<f64>() / n;
    let var = if v.len() > 1 {
        v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (n - 1.0)
    } else {
        0.0
    };
    (m, var.sqrt())
}

#[cfg(test)]
mod tests {
    use super::*;
    use pumpbench_host_core::topics::{DeltaP, LineCodes, ModelQ, QMeasured, UnitStep};

    fn settings() -> ViewSettings {
        ViewSettings {
            rate_hz: 10.0,
            window_s: 2.0,
            steps: 6,
            freq_hz: 6.0,
            mode: "run",
            control: false,
            title: String::new(),
        }
    }

    fn sample(st: &mut LiveState, t: f64, q: f64) {
        st.on_event(
            &RunEvent::DeltaP(DeltaP {
                t_s: t,
                p_a_pa: 0.0,
                p_b_pa: 0.0,
                delta_p_pa: 10.0 * q,
            }),
            0.0,
        );
        st.on_event(
            &RunEvent::QMeasured(QMeasured {
                t_s: t,
                q_ul_s: Some(q),
                calibrated: true,
            }),
            0.0,
        );
        st.on_event(
            &RunEvent::ModelQ(ModelQ {
                t_s: t,
                q_out_ul_s: q + 0.1,
                q_in_ul_s: 0.0,
                q_v1_ul_s: 0.0,
                q_c_ul_s: 0.0,
                q_v2_ul_s: 0.0,
            }),
            0.0,
        );
    }

    fn edge(st: &mut LiveState, t: f64, step: u8, cycle: u32) -> Vec<Value> {
        st.on_event(
            &RunEvent::Step(UnitStep {
                t_s: t,
                t_unit_us: 0,
                step_index: step,
                cycle_index: cycle,
                lines: LineCodes {
                    v1_state: 0,
                    c_state: 1,
                    v2_state: 2,
                },
            }),
            0.0,
        )
    }

    #[test]
    fn decimates_to_the_rate_and_bounds_the_window() {
        let mut st = LiveState::new(settings());
        for i in 0..1000 {
            sample(&mut st, f64::from(i) * 0.01, 1.0);
        }
        // 10 s at 100 Hz, decimated to 10 Hz: 100 rows made, the 2 s window keeps ~21.
        assert!((99..=101).contains(&st.rows_total), "{}", st.rows_total);
        assert!(st.window_len() <= settings().capacity() + 1);
        let f = st.take_frame().expect("a frame");
        let t = f["t"].as_array().unwrap();
        assert!(t.len() <= settings().capacity(), "{}", t.len());
        assert!(st.take_frame().is_none(), "nothing new");
        let snap = st.snapshot(json!({}));
        assert_eq!(snap["points"]["t"].as_array().unwrap().len(), st.rows.len());
    }

    #[test]
    fn steady_cycles_make_an_overlay_with_mean_and_spread() {
        let mut st = LiveState::new(settings());
        let mut got_overlay = 0;
        // f = 6 Hz, 6 steps: a cycle lasts 1 s.
        for cycle in 0..5u32 {
            for step in 0..6u8 {
                let t0 = f64::from(cycle) + f64::from(step) / 6.0;
                got_overlay += edge(&mut st, t0, step, cycle).len();
                for k in 0..17 {
                    let t = t0 + f64::from(k) * 0.01;
                    sample(&mut st, t, f64::from(step) + 0.01 * f64::from(cycle));
                }
            }
        }
        edge(&mut st, 5.0, 0, 5);
        // Cycles 1..=4 are steady (cycle 0 is not); each completion sends an overlay.
        assert!(got_overlay >= 3, "{got_overlay}");
        let o = st.overlay.clone().expect("overlay");
        assert_eq!(o["cycles"], json!(4));
        let mean = o["qm_mean"].as_array().unwrap();
        let sd = o["qm_sd"].as_array().unwrap();
        assert_eq!(mean.len(), settings().cycle_bins());
        let finite: Vec<f64> = sd.iter().filter_map(Value::as_f64).collect();
        assert!(!finite.is_empty());
        assert!(finite.iter().all(|s| *s < 0.02), "{finite:?}");
    }

    #[test]
    fn a_gap_breaks_the_curve_and_spoils_the_cycle() {
        let mut st = LiveState::new(settings());
        edge(&mut st, 0.0, 0, 1);
        sample(&mut st, 0.1, 1.0);
        st.on_event(
            &RunEvent::LinkGap(pumpbench_host_core::topics::LinkGap {
                t_s: 0.2,
                event: "lost".into(),
                reason: "test".into(),
                t_lost_s: 0.2,
                gap_s: 0.0,
                wall_gap_s: 0.0,
                attempts: 0,
                unit_clock_reset: false,
            }),
            0.0,
        );
        assert!(!st.fold.as_ref().unwrap().clean);
        let f = st.take_frame().unwrap();
        assert!(f["qm"].as_array().unwrap().iter().any(Value::is_null));
    }

    #[test]
    fn logs_are_bounded() {
        let mut st = LiveState::new(settings());
        for i in 0..(LOG_LINES_KEPT + 50) {
            st.on_event(
                &RunEvent::Log(pumpbench_host_core::events::LogLine {
                    t_s: i as f64,
                    level: LogLevel::Info,
                    message: format!("line {i}"),
                    name: "test".into(),
                }),
                0.0,
            );
        }
        let snap = st.snapshot(json!({"extra": 1}));
        assert_eq!(snap["logs"].as_array().unwrap().len(), LOG_LINES_KEPT);
        assert_eq!(snap["extra"], json!(1));
    }
    #[test]
    fn a_snapshot_in_parts_holds_the_same_rows_and_edges_as_the_whole() {
        let mut cfg = settings();
        cfg.rate_hz = 100.0;
        cfg.window_s = 60.0;
        let mut st = LiveState::new(cfg);
        let mut k = 0u32;
        for i in 0..5000 {
            let t = i as f64 * 0.01;
            sample(&mut st, t, (t * 3.0).sin());
            if i % 37 == 0 {
                edge(&mut st, t, (k % 6) as u8, k / 6);
                k += 1;
            }
        }
        let _ = st.take_frame();
        let whole = st.snapshot(json!({}));
        let cols = |v: &Value, key: &str| -> Vec<f64> {
            v[key]
                .as_array()
                .unwrap()
                .iter()
                .map(|x| x.as_f64().unwrap_or(f64::NAN))
                .collect()
        };
        let (first, cur) = st.snapshot_first(json!({}), 700);
        let mut cur = cur.expect("more rows than one part");
        assert_eq!(first["type"], "snapshot");
        let mut t = cols(&first["points"], "t");
        let mut qm = cols(&first["points"], "qm");
        let mut edges: Vec<Value> = first["points"]["edges"].as_array().unwrap().clone();
        assert_eq!(t.len(), 700);
        let mut parts = 0;
        while let Some(p) = st.snapshot_next(&mut cur, 700) {
            assert_eq!(p["type"], "points");
            assert_eq!(
                p["snapshot"], true,
                "a part is marked as such (no latency counted)"
            );
            assert!(p["t"].as_array().unwrap().len() <= 700);
            t.extend(cols(&p, "t"));
            qm.extend(cols(&p, "qm"));
            edges.extend(p["edges"].as_array().unwrap().iter().cloned());
            parts += 1;
        }
        assert!(parts >= 6, "{parts} parts");
        assert_eq!(t, cols(&whole["points"], "t"));
        assert_eq!(qm.len(), cols(&whole["points"], "qm").len());
        assert_eq!(&edges, whole["points"]["edges"].as_array().unwrap());
        assert!(st.snapshot_next(&mut cur, 700).is_none(), "done stays done");
        // A short window is one frame, as before.
        let (one, none) = LiveState::new(settings()).snapshot_first(json!({}), 700);
        assert!(none.is_none());
        assert_eq!(one["type"], "snapshot");
    }
}
