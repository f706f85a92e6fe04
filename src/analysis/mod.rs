//! Analysis of recordings: export of any topic to CSV ([`export`]), safe output files
//! ([`output`]) and the drift over hours ([`trend`]). Fits live in [`crate::fit`].

pub mod export;
pub mod figures;
pub mod import;
pub mod output;
pub mod trend;
pub mod young;
