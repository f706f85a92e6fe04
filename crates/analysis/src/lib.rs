//! Analysis of recordings: fits of the model's parameters ([`fit`]), replay-and-compare
//! ([`replay`]), import of scope captures ([`import`]), export of any topic to CSV or
//! Parquet ([`export`]), the drift over hours ([`trend`]), the static Young modulus
//! ([`young`]) and the figures ([`figures`], [`run_figure`]).
//!
//! Synchronous library code over files: it may not depend on tokio, the runtime, the
//! conformance suite or the CLI (its `Cargo.toml` has none of them).
#![warn(missing_docs)]

pub mod export;
mod export_parquet;
pub mod figures;
pub mod fit;
pub mod import;
pub mod plan;
pub mod replay;
pub mod run_figure;
pub mod trend;
pub mod young;
