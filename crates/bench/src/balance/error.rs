//! The balance module's error type.

/// What went wrong with the balance, its link or the Q_av fit.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum BalanceError {
    /// A setting is out of its range.
    #[error("setting {name} = {value} is out of range ({allowed})")]
    InvalidSetting {
        /// Field name, with its unit.
        name: &'static str,
        /// The value given.
        value: f64,
        /// The allowed range, in words.
        allowed: &'static str,
    },
    /// An input value is NaN or infinite.
    #[error("{what} = {value} is not finite")]
    NonFinite {
        /// What the value is, with its unit.
        what: &'static str,
        /// The value.
        value: f64,
    },
    /// The fit needs more points.
    #[error("{points} points fitted, at least {min} are needed")]
    TooFewPoints {
        /// Points available.
        points: usize,
        /// Minimum.
        min: usize,
    },
    /// All fitted points share one time: no slope.
    #[error("all {points} points are at the same time")]
    DegenerateTimes {
        /// Points available.
        points: usize,
    },
    /// An I/O error on the balance link.
    #[error("balance I/O while {context}")]
    Io {
        /// What was being done.
        context: &'static str,
        /// The underlying error.
        #[source]
        source: std::io::Error,
    },
    /// The other end closed the link.
    #[error("balance link closed")]
    Disconnected,
    /// The balance answered `ES` (invalid command, or no stable weight within 40 s).
    #[error("balance replied ES (command refused or no stable reading)")]
    ErrorReply,
    /// No reading arrived in time.
    #[error("no balance reading within {waited_ms} ms")]
    Timeout {
        /// How long was waited, ms.
        waited_ms: u64,
    },
}
