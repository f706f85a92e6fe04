//! Analysis of recordings: export of any topic to CSV ([`export`]) and safe output files
//! ([`output`]). Fits live in [`crate::fit`].

pub mod export;
pub mod figures;
pub mod import;
pub mod output;
pub mod young;
