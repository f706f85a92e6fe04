//! The bench service: the host's processing core, the sans-IO sequencer, the event
//! stream and the async session around them; a run as a validated plan.
pub mod balances;
pub mod core;
pub mod disk;
pub mod events;
pub mod inputs;
pub mod plan;
pub mod recording;
pub mod sequencer;
pub mod session;
pub mod split;
pub mod trace;
