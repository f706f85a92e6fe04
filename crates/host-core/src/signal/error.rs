//! The signal chain's error type.

/// Why a signal-chain operation was refused. Structured fields, no strings.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum SignalError {
    /// The channel mask selects no channel or a channel above 4.
    #[error("channel mask {mask:#04x} selects no channel or a channel above 4")]
    BadChannelMask {
        /// The offending mask.
        mask: u8,
    },
    /// A pressure sensor (a or b) is not among the sampled channels.
    #[error("ADC channel {channel} (a ΔP sensor) is not in the channel mask")]
    MissingSensorChannel {
        /// The missing channel.
        channel: usize,
    },
    /// A sample holds a different number of counts than the layout has channels.
    #[error("sample has {got} counts, the channel layout has {expected}")]
    WrongChannelCount {
        /// Channels in the layout.
        expected: usize,
        /// Counts in the sample.
        got: usize,
    },
    /// A zero reading has too few samples.
    #[error("zero reading has {samples} samples, at least {min_samples} are needed")]
    ZeroTooShort {
        /// Samples taken.
        samples: u64,
        /// Required.
        min_samples: u64,
    },
    /// A zero-reading channel touched the ends of the ADC range (clipped: the mean is
    /// biased).
    #[error("zero reading: channel {channel} saturated the ADC in {saturated} samples")]
    ZeroSaturated {
        /// Channel.
        channel: usize,
        /// Samples at 0 or at full scale.
        saturated: u64,
    },
    /// A zero-reading channel varied more than allowed (lines not vented, or flow).
    #[error("zero reading: channel {channel} has std {std_counts} counts > {max_std_counts}")]
    ZeroNoisy {
        /// Channel.
        channel: usize,
        /// Standard deviation over the window, counts.
        std_counts: f64,
        /// The limit, counts.
        max_std_counts: f64,
    },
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
    /// Samples must come in strictly increasing time order.
    #[error("sample at t = {t_s} s does not follow the previous one at {last_t_s} s")]
    TimeNotIncreasing {
        /// The sample's time, s.
        t_s: f64,
        /// The previous sample's time, s.
        last_t_s: f64,
    },
    /// A cycle start arrived for a time older than the kept sample history.
    #[error(
        "cycle {cycle_index} starts at {t_s} s, before the oldest kept sample at {oldest_t_s} s"
    )]
    CycleStartTooLate {
        /// Cycle number.
        cycle_index: u32,
        /// Its start, s.
        t_s: f64,
        /// Oldest sample still in the history, s.
        oldest_t_s: f64,
    },
    /// Cycle starts must increase in both index and time.
    #[error(
        "cycle {cycle_index} at {t_s} s does not follow cycle {last_cycle_index} at {last_t_s} s"
    )]
    CycleStartOutOfOrder {
        /// Cycle number.
        cycle_index: u32,
        /// Its start, s.
        t_s: f64,
        /// The previous cycle number.
        last_cycle_index: u32,
        /// The previous start, s.
        last_t_s: f64,
    },
    /// More cycles are open at once than the calibrator keeps.
    #[error("cycle {cycle_index}: already {max} cycles open (is the cycle period right?)")]
    TooManyOpenCycles {
        /// Cycle number refused.
        cycle_index: u32,
        /// The limit.
        max: usize,
    },
    /// Two series that must have the same length do not.
    #[error("measured series has {measured} samples, model series {model}")]
    LengthMismatch {
        /// Measured samples.
        measured: usize,
        /// Model samples.
        model: usize,
    },
    /// An empty series where at least one sample is needed.
    #[error("empty series")]
    Empty,
}
