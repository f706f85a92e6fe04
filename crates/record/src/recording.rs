//! The recorder as a subscriber of the event stream: every recorded event becomes one
//! message on its topic, at its log time (the run's start on the wall clock + run time);
//! the run configuration is written once the start is known, with `start_time_utc`.

use crate::{
    split::{part_path, SplitPolicy, Splitter},
    RecordSender, METADATA_SPLIT,
};
use pumpbench_host_core::{
    events::{RunEvent, RunStart, Subscriber},
    Nanos,
};
use std::collections::BTreeMap;

/// Writes the stream into a recording.
pub struct RecorderSubscriber {
    sender: RecordSender,
    run_config: Option<BTreeMap<String, String>>,
    /// Wait for queue space instead of dropping (replay, the virtual clock: nothing runs
    /// in real time there, so waiting loses nothing); and flush a chunk every
    /// [`FLUSH_EVERY_S`] of run time, as the writer does every 500 ms of wall-clock time
    /// in a real run, so that a file cut short keeps what came before.
    lossless: bool,
    last_flush_s: f64,
    /// Split recordings (None: one file).
    splitter: Option<Splitter>,
}

/// Run time between chunk flushes of a lossless (virtual-clock or replayed) recording, s.
pub const FLUSH_EVERY_S: f64 = 0.5;

impl RecorderSubscriber {
    /// A subscriber into `sender`; `run_config` is written (with the start time added)
    /// when the run's start is known.
    pub fn new(sender: RecordSender, run_config: BTreeMap<String, String>, lossless: bool) -> Self {
        RecorderSubscriber {
            sender,
            run_config: Some(run_config),
            lossless,
            last_flush_s: f64::NEG_INFINITY,
            splitter: None,
        }
    }

    /// Splits the recording by `policy` at cycle starts; `output` is `--output` as given
    /// (the recorder writes part 0, [`part_path`]`(output, 0)`). Writes part 0's `split`
    /// record.
    pub fn with_split(mut self, policy: SplitPolicy, output: &std::path::Path) -> Self {
        if policy.is_active() {
            let first = part_path(output, 0);
            let _ = self
                .sender
                .record_metadata(METADATA_SPLIT, policy.record(0, &first, None));
            self.splitter = Some(Splitter {
                policy,
                output: output.to_path_buf(),
                index: 0,
                part_start_s: 0.0,
                part_start_bytes: 0,
            });
        }
        self
    }

    /// At a cycle start (a table step 0 of the run proper), starts the next part if due.
    fn maybe_split(&mut self, ev: &RunEvent) {
        let Some(sp) = self.splitter.as_mut() else {
            return;
        };
        let RunEvent::Step(step) = ev else { return };
        // Run time is NaN for the zero reading's edges.
        if step.step_index != 0 || step.t_s.is_nan() || step.t_s <= 0.0 {
            return;
        }
        let bytes = self.sender.stats().bytes_written;
        if !sp.due(step.t_s, bytes) {
            return;
        }
        sp.index += 1;
        sp.part_start_s = step.t_s;
        sp.part_start_bytes = bytes;
        let path = part_path(&sp.output, sp.index);
        let record = sp
            .policy
            .record(sp.index, &part_path(&sp.output, 0), Some(step.t_s));
        // A failure to open the next part stops the writer: the run ends as on a full disk.
        let _ = self.sender.split(path, record);
    }
}

/// RFC 3339 text of a Unix time in ns (UTC).
pub fn rfc3339_from_unix_ns(ns: u64) -> String {
    time::OffsetDateTime::from_unix_timestamp_nanos(i128::from(ns))
        .ok()
        .and_then(|t| {
            t.format(&time::format_description::well_known::Rfc3339)
                .ok()
        })
        .unwrap_or_else(|| format!("{ns} ns after 1970-01-01T00:00:00Z"))
}

/// Parses an RFC 3339 time (`2026-12-15T09:30:00Z`, `2026-12-15T10:30:00+01:00`) into
/// Unix ns; `None` if it is not one or lies before 1970.
pub fn unix_ns_from_rfc3339(text: &str) -> Option<u64> {
    let t =
        time::OffsetDateTime::parse(text.trim(), &time::format_description::well_known::Rfc3339)
            .ok()?;
    u64::try_from(t.unix_timestamp_nanos()).ok()
}

impl Subscriber for RecorderSubscriber {
    fn on_start(&mut self, start: RunStart) {
        if let Some(mut cfg) = self.run_config.take() {
            cfg.insert("start_time_utc".into(), rfc3339_from_unix_ns(start.unix_ns));
            cfg.insert("start_time_unix_ns".into(), start.unix_ns.to_string());
            let _ = self.sender.record_metadata(crate::METADATA_RUN_CONFIG, cfg);
        }
    }

    fn on_event(&mut self, log_time: Nanos, ev: &RunEvent) {
        self.maybe_split(ev);
        if self.lossless {
            let t = ev.t_s();
            if t >= self.last_flush_s + FLUSH_EVERY_S {
                if self.last_flush_s.is_finite() {
                    self.sender.request_flush();
                }
                self.last_flush_s = t;
            }
        }
        let Some((topic, json)) = ev.encode_json(log_time) else {
            return;
        };
        // A full queue or a stopped writer is counted by the recorder (its stats and
        // `recorder` metadata); a failed writer stops the run through its first error.
        let _ = if self.lossless {
            self.sender.record_json_blocking(topic, log_time, json)
        } else {
            self.sender.try_record_json(topic, log_time, json)
        };
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rfc3339_round_trips_with_offsets() {
        let ns = 1_765_790_400_123_456_789;
        let text = rfc3339_from_unix_ns(ns);
        assert_eq!(text, "2025-12-15T09:20:00.123456789Z");
        assert_eq!(unix_ns_from_rfc3339(&text), Some(ns));
        assert_eq!(
            unix_ns_from_rfc3339("2025-12-15T10:20:00.123456789+01:00"),
            Some(ns)
        );
        assert_eq!(unix_ns_from_rfc3339("yesterday"), None);
        assert_eq!(unix_ns_from_rfc3339("1960-01-01T00:00:00Z"), None);
    }
}
