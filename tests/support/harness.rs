//! The one test harness of the integration tests: the binary under test, scratch space per
//! test area, the committed recordings, and the paper's six-step table.
#![allow(dead_code)] // each test binary uses the part it needs

use std::{
    path::{Path, PathBuf},
    process::Command,
};

/// The `pumpbench` binary under test.
pub fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_pumpbench"))
}

/// A fresh, empty folder for `area`'s test `name` in this test process (removed and made
/// anew).
pub fn scratch_dir(area: &str, name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("pumpbench-{area}-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// The path `name` in `area`'s folder of this test process (the folder is made once and
/// kept for the process).
pub fn temp_in(area: &str, name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("pumpbench-{area}-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir.join(name)
}

/// A committed recording in `recordings/`.
pub fn committed(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("recordings")
        .join(name)
}

/// The paper's default six steps (V1, C, V2; true = +p0, the line closed or pushed down).
pub const PAPER_STEPS: [[bool; 3]; 6] = [
    [false, false, true],
    [true, false, true],
    [true, false, false],
    [true, true, false],
    [true, true, true],
    [false, true, true],
];
