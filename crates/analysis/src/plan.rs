//! An experiment plan's recording (`run --plan`) as one dataset per segment, so that
//! `fit` fits every segment jointly (one E, one η, each segment with its own Q_av
//! calibration) through the joint fit of several recordings.
//!
//! Segment k's dataset is the inputs from segment k's warm-up edge to segment k+1's, with
//! the balance's run times shifted so that the segment's warm-up edge is run time 0; its
//! core configuration is the plan's with the segment's drive, settle cycles and balance
//! window, as a single run of that segment would have, and the sensor offsets the run had
//! at the segment's start (after the run's zero reading, or the segment's own with
//! `rezero`), so that no zero phase is needed.

use firmware_protocol::LineState;
use pumpbench_host_core::{
    core::{CoreConfig, CoreError, HostCore, QavMode},
    events::{At, EventSink, RunEvent},
};
use pumpbench_record::inputs::{describe, feed_one, CoreInput};

/// Collects the run times of the plan's segment starts.
struct Starts(Vec<f64>);

impl EventSink for Starts {
    fn emit(&mut self, _at: At, ev: RunEvent) {
        if let RunEvent::PlanSegment(s) = ev {
            self.0.push(s.t_s);
        }
    }
}

/// One segment of a plan, as a recording of its own.
#[derive(Debug, Clone)]
pub struct SegmentData {
    /// The segment's index in the plan.
    pub index: usize,
    /// Its core configuration (a single run at its drive).
    pub cfg: CoreConfig,
    /// Its inputs (the segment's, from its warm-up edge).
    pub inputs: Vec<CoreInput>,
}

/// The segments of a plan's recording (`cfg.segments` non-empty); an empty list for a
/// single run. The recording is replayed once to find where each segment starts.
pub fn split_segments(
    cfg: &CoreConfig,
    inputs: &[CoreInput],
) -> Result<Vec<SegmentData>, CoreError> {
    if cfg.segments.is_empty() {
        return Ok(Vec::new());
    }
    let mut core = HostCore::new(cfg.clone())?;
    let mut starts = Starts(Vec::new());
    // The sensor chain at each segment's start (after the input that started it).
    let mut chains = Vec::new();
    for (i, input) in inputs.iter().enumerate() {
        feed_one(&mut core, input, &mut starts).map_err(|e| CoreError::At {
            input: describe(i, input),
            source: Box::new(e),
        })?;
        if starts.0.len() > chains.len() {
            chains.push(*core.sensor_chain());
        }
    }
    // The segments as the run had them: a setpoint's trim segments are added as it runs.
    let segments = core.segments().to_vec();
    // Where each segment's warm-up edge is among the inputs: a commanded edge with a line
    // not vented, not the restart edge after a gap.
    let mut at: Vec<usize> = Vec::new();
    let mut down = false;
    let mut table_len = cfg.drive.sequence.len();
    for (i, input) in inputs.iter().enumerate() {
        match input {
            CoreInput::Lost(_) => down = true,
            CoreInput::Step {
                step_index, lines, ..
            } => {
                let vented = [lines.v1, lines.c, lines.v2]
                    .iter()
                    .all(|l| *l == LineState::Vented);
                if usize::from(*step_index) < table_len || vented {
                    continue;
                }
                if down {
                    down = false;
                    continue;
                }
                at.push(i);
                if let Some(next) = segments.get(at.len()) {
                    table_len = next.drive.sequence.len();
                }
            }
            _ => {}
        }
    }
    let n = at
        .len()
        .min(starts.0.len())
        .min(segments.len())
        .min(chains.len());
    let mut out = Vec::with_capacity(n);
    for k in 0..n {
        let seg = &segments[k];
        let end = at.get(k + 1).copied().unwrap_or(inputs.len());
        let t0 = starts.0[k];
        let mut own = Vec::with_capacity(end - at[k]);
        for input in &inputs[at[k]..end] {
            match input {
                CoreInput::Balance(t, m) => own.push(CoreInput::Balance(t - t0, *m)),
                CoreInput::Reading(r) => {
                    let mut r = r.clone();
                    r.t_s -= t0;
                    own.push(CoreInput::Reading(r));
                }
                CoreInput::Passthrough(_) => {}
                other => own.push(other.clone()),
            }
        }
        let mut c = cfg.clone();
        c.chain = chains[k];
        c.drive = seg.drive.clone();
        c.segments.clear();
        c.calibrator.cycle_period_s = seg.cycle_s();
        c.calibrator.first_steady_cycle = seg.settle_cycles;
        if let QavMode::Balance {
            ref mut steady_from_s,
            ..
        } = c.q_av
        {
            *steady_from_s = seg.steady_from_s(0.0);
        }
        out.push(SegmentData {
            index: k,
            cfg: c,
            inputs: own,
        });
    }
    Ok(out)
}
