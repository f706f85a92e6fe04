//! The bench service: the host's processing core and the async session around it.
pub mod core;
pub mod inputs;
pub mod session;
