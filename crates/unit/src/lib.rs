//! The simulated control unit: a fake of the firmware that speaks
//! `firmware_protocol` exactly as a real unit would (README of that crate = the spec),
//! with the pump model as its "true" physics and programmable faults.
//!
//! Sans-IO: it owns no clock and no link (the tokio task that serves it is
//! `pumpbench_runtime::unit_task`). It may not depend on the host core or anything above it.
//!
//! ```text
//!             HostMsg                          UnitMsg
//!  link rx ──────────► run_unit ─on_message──► SimUnit ──out──► run_unit ──► link tx
//!                      (task)   ─advance(now)─►  │  (sans-IO)    drop / latency / unplug
//!                                                ▼
//!                         Physics: 3 × MembraneModel, routing → Q_out, line pressures
//!                         Sensors: ΔP = R_sense·Q_out, 40PC001B, line transducers,
//!                                  noise + drift → 12-bit ADC counts
//! ```
//!
//! - [`SimUnit`] is the sans-IO state machine. It owns no clock: every call carries the
//!   unit time (`UnitMicros`) and the machine processes everything due up to that time
//!   (scheduled edges, sequence edges, samples, the watchdog) in time order, so edges are
//!   applied at exactly their due time whatever the caller's tick is.
//! - [`run_unit`] is the thin tokio task: it reads time only through `tokio::time`, feeds
//!   received messages to the state machine, advances it at a fixed tick and sends what
//!   comes out, applying the link-level [`Faults`] (dropped frames, latency, unplugging).
//! - [`UnitSettings`] holds the unit's truth (pump, model options, sensors, ADC, noise,
//!   seed) and its [`Faults`].
//!
//! Modelling choices where the spec or the model is silent are listed on [`SimUnit`].

pub mod physics;
pub mod settings;
pub mod sim;
#[cfg(test)]
mod tests;

pub use physics::{Physics, PhysicsSample};
pub use settings::{Deviation, Faults, SensorSettings, UnitSettings, UnknownDeviation, Unplug};
pub use sim::{SimUnit, UnitError, EDGE_STEP_INDEX_COMMAND, FRAME_ERROR_REPORT_INTERVAL_US};
