//! The host core of pumpbench, sans-IO: unit messages and balance readings in, one typed
//! event stream out. The signal chain (counts → V → Pa → ΔP → calibrated Q(t)), the
//! balance's Q_av, the sequencer (the host's side of the protocol as a state machine), the
//! event stream and its topics, the host core itself and the model trace the fit replays.
//!
//! It never touches a socket, a file or a clock: callers pass the time. It may not depend on
//! tokio, the OS links, the recorder or anything above it (its `Cargo.toml` has none of
//! them, so such a use does not compile).
#![warn(missing_docs)]

pub mod balance;
pub mod core;
pub mod cycles;
pub mod events;
pub mod gaps;
pub mod qav;
pub mod schedule;
pub mod segments;
pub mod sequencer;
pub mod setpoint;
pub mod signal;
pub mod table;
pub mod timebase;
pub mod topics;
pub mod trace;

#[cfg(test)]
mod plan_tests;

use std::time::Duration;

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
