//! The recorder: one MCAP file per run (README §"Recordings").
//!
//! ```text
//!  link / signal / model / balance tasks
//!        │ Recorder::try_record(log_time, &msg)   (JSON-encoded on the caller;
//!        ▼                                          full queue ⇒ counted drop)
//!  bounded std::sync::mpsc queue ──▶ writer thread ──▶ mcap::Writer (zstd chunks)
//!                                    flush ≤ 500 ms, finish on close/drop/error
//! ```
//!
//! - [`topics`]: every topic, its message struct and JSON Schema.
//! - [`writer`]: [`Recorder`], [`RecordSender`], options, metadata and counters.
//! - [`reader`]: [`Recording`] (finished files) and [`StreamingReader`]
//!   (tolerates a truncated file, e.g. after SIGKILL).
//! - [`salvage`]: reads a damaged file: every intact chunk, the lost time ranges, a
//!   memory budget ([`salvage::ReadLimits`]).
//!
//! Metadata records: `"run_config"` and `"calibration"` (from the caller),
//! `"versions"` (pumpbench, protocol and mcap versions) and `"recorder"`
//! (messages and drops per topic, written on close).

pub mod error;
mod mcap_file;
pub mod reader;
pub mod salvage;
pub mod stream;
pub mod topics;
pub mod writer;

use std::time::Duration;

pub use error::{ReadError, RecordError};
pub use reader::{
    count_topics, decode_all, read_tolerant, ChannelInfo, RecordedMessage, Recording, StreamEnd,
    StreamingReader, TolerantRead,
};
pub use topics::{
    BalanceReading, CycleQav, DeltaP, FoxgloveLog, FoxgloveTime, LineCodes, LinePressures, LinkGap,
    LinkStats, ModelQ, QMeasured, RawBatch, RunSummary, SignalVolts, Topic, TopicMessage,
    UnitFault, UnitStatus, UnitStep, MESSAGE_ENCODING, RECORDING_FORMAT, SCHEMA_ENCODING,
};
pub use writer::{
    versions_metadata, RecordSender, Recorder, RecorderOptions, RecorderStats, RecordingSummary,
    RunMetadata,
};

/// Name of the caller's run configuration metadata record.
pub const METADATA_RUN_CONFIG: &str = "run_config";
/// Name of the software versions metadata record.
pub const METADATA_VERSIONS: &str = "versions";
/// Name of the calibration metadata record.
pub const METADATA_CALIBRATION: &str = "calibration";
/// Name of the recorder's own counters metadata record (written on close).
pub const METADATA_RECORDER: &str = "recorder";
/// Metadata record of a split recording's part: `index` (0, 1, …), `first_file` (the
/// name of part 0), `split_every_s` / `split_size_mb` (the policy), `t_start_s` (run
/// time at which the part begins: a cycle start; absent for part 0).
pub const METADATA_SPLIT: &str = "split";
/// Metadata record a split recording's part ends with when the run goes on in another
/// part: `index` and `next_file` of that part. The last part has none.
pub const METADATA_SPLIT_NEXT: &str = "split_next";

/// An MCAP timestamp: nanoseconds (log and publish time of a message).
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Default)]
pub struct Nanos(pub u64);

impl Nanos {
    /// From seconds; negative and NaN give 0, too large saturates.
    pub fn from_secs_f64(t_s: f64) -> Nanos {
        // `as` saturates and maps NaN to 0.
        Nanos((t_s * 1e9) as u64)
    }

    /// From microseconds (saturating).
    pub const fn from_us(t_us: u64) -> Nanos {
        Nanos(t_us.saturating_mul(1000))
    }

    /// From a duration (saturating).
    pub fn from_duration(d: Duration) -> Nanos {
        Nanos(u64::try_from(d.as_nanos()).unwrap_or(u64::MAX))
    }

    /// Wall-clock time since the Unix epoch (0 if the clock is before it): the one place
    /// the wall clock is read (a run's start).
    #[allow(clippy::disallowed_methods)]
    pub fn now_unix() -> Nanos {
        std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(Nanos::from_duration)
            .unwrap_or_default()
    }

    /// As seconds.
    pub fn as_secs_f64(self) -> f64 {
        self.0 as f64 * 1e-9
    }
}

#[cfg(test)]
mod tests;
