//! The CLI end to end at the process boundary, every command in one test binary (one link
//! for all of them): `cargo test --test cli` runs them, `cargo test --test cli fit::` one
//! command's.

#[path = "../support/harness.rs"]
mod harness;

mod exit_codes;
mod export;
mod fit;
mod hardening;
mod help;
mod import;
mod model;
mod plan;
mod progress;
mod reconnect;
mod run;
mod split;
mod time_order;
mod trend;
mod young;
