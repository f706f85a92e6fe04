//! Split recordings (`run --split-every DURATION`, `--split-size MB`): the recorder starts a
//! new MCAP file at a cycle boundary once the current one spans the duration or holds the
//! size. Parts are named `STEM-0000.mcap`, `STEM-0001.mcap`, … after `--output STEM.mcap`;
//! each is complete on its own (every metadata record repeated, the same `run_config` and
//! so the same time base) and the split happens at one point of the recorder's queue, so
//! the parts' messages, concatenated, are the unsplit run's.

use std::{
    collections::BTreeMap,
    path::{Path, PathBuf},
};

/// A cycle start this close before the split time counts as at it (the unit's edges fall
/// on whole µs, a few µs off the nominal schedule), s.
const SPLIT_SLACK_S: f64 = 1e-3;

/// When to start the next part (the first limit reached wins).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct SplitPolicy {
    /// Run time a part spans, s.
    pub every_s: Option<f64>,
    /// Bytes a part holds before the next cycle start splits it.
    pub size_bytes: Option<u64>,
}

impl SplitPolicy {
    /// Whether any limit is set.
    pub fn is_active(&self) -> bool {
        self.every_s.is_some() || self.size_bytes.is_some()
    }

    /// The `split` metadata record of part `index` (starting at run time `t_start_s`).
    pub fn record(
        &self,
        index: u32,
        first_file: &Path,
        t_start_s: Option<f64>,
    ) -> BTreeMap<String, String> {
        let mut m = BTreeMap::new();
        m.insert("index".into(), index.to_string());
        m.insert(
            "first_file".into(),
            first_file
                .file_name()
                .map(|n| n.to_string_lossy().into_owned())
                .unwrap_or_default(),
        );
        if let Some(s) = self.every_s {
            m.insert("split_every_s".into(), s.to_string());
        }
        if let Some(b) = self.size_bytes {
            m.insert("split_size_mb".into(), (b as f64 / 1e6).to_string());
        }
        if let Some(t) = t_start_s {
            m.insert("t_start_s".into(), t.to_string());
        }
        m
    }
}

/// Part `index` of a split recording named after `output`: `STEM-0007.EXT`.
pub fn part_path(output: &Path, index: u32) -> PathBuf {
    let stem = output
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_else(|| "run".into());
    let ext = output
        .extension()
        .map(|e| e.to_string_lossy().into_owned())
        .unwrap_or_else(|| "mcap".into());
    output.with_file_name(format!("{stem}-{index:04}.{ext}"))
}

/// The state a recorder subscriber keeps to split.
#[derive(Debug, Clone)]
pub(crate) struct Splitter {
    pub policy: SplitPolicy,
    /// `--output` as given (parts are named after it).
    pub output: PathBuf,
    /// Index of the current part.
    pub index: u32,
    /// Run time at which the current part began, s.
    pub part_start_s: f64,
    /// Bytes written before the current part began.
    pub part_start_bytes: u64,
}

impl Splitter {
    /// Whether a cycle starting at run time `t_s` begins a new part, with `bytes_written`
    /// so far.
    pub fn due(&self, t_s: f64, bytes_written: u64) -> bool {
        if !t_s.is_finite() || t_s <= self.part_start_s {
            return false;
        }
        let by_time = self
            .policy
            .every_s
            .is_some_and(|e| t_s - self.part_start_s >= e - SPLIT_SLACK_S);
        let by_size = self
            .policy
            .size_bytes
            .is_some_and(|b| bytes_written.saturating_sub(self.part_start_bytes) >= b);
        by_time || by_size
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parts_are_numbered_after_the_output() {
        assert_eq!(
            part_path(Path::new("/tmp/x/run.mcap"), 3),
            PathBuf::from("/tmp/x/run-0003.mcap")
        );
        assert_eq!(
            part_path(Path::new("day"), 0),
            PathBuf::from("day-0000.mcap")
        );
    }

    #[test]
    fn due_by_time_or_size() {
        let s = Splitter {
            policy: SplitPolicy {
                every_s: Some(60.0),
                size_bytes: Some(1000),
            },
            output: "r.mcap".into(),
            index: 0,
            part_start_s: 0.0,
            part_start_bytes: 0,
        };
        assert!(!s.due(59.0, 10));
        assert!(s.due(60.0, 10));
        assert!(s.due(1.0, 1000));
        assert!(!s.due(f64::NAN, 5000));
    }
}
