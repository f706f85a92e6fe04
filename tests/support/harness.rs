//! The one test harness of the integration tests: the binary under test, scratch space per
//! test area, the committed recordings, the paper's six-step table, and [`SimRun`], the
//! argument list of a `pumpbench run --sim`.
#![allow(dead_code)] // each test binary uses the part it needs

use std::{
    ffi::{OsStr, OsString},
    fmt::Display,
    path::{Path, PathBuf},
    process::{Command, Output},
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

/// The arguments of a `pumpbench run --sim`, flag by flag in the order given, after
/// `run --sim --sim-clock virtual` (or `run --sim` with [`SimRun::real_clock`]):
///
/// ```ignore
/// let o = SimRun::new().pump("III").duration("12s").seed(3).output(&rec).json().run();
/// ```
#[derive(Debug, Clone)]
pub struct SimRun {
    args: Vec<OsString>,
}

impl Default for SimRun {
    fn default() -> Self {
        Self::new()
    }
}

impl SimRun {
    /// `run --sim --sim-clock virtual`: as fast as the CPU allows, the same payloads for the
    /// same seed.
    pub fn new() -> Self {
        Self::real_clock().arg("--sim-clock").arg("virtual")
    }

    /// `run --sim` on the real clock.
    pub fn real_clock() -> Self {
        SimRun {
            args: vec!["run".into(), "--sim".into()],
        }
    }

    /// One more argument, as given.
    pub fn arg(mut self, a: impl AsRef<OsStr>) -> Self {
        self.args.push(a.as_ref().to_os_string());
        self
    }

    /// More arguments, as given.
    pub fn args<I, A>(self, more: I) -> Self
    where
        I: IntoIterator<Item = A>,
        A: AsRef<OsStr>,
    {
        more.into_iter().fold(self, Self::arg)
    }

    fn flag(self, name: &str, value: impl Display) -> Self {
        self.arg(name).arg(value.to_string())
    }

    fn path(self, name: &str, path: impl AsRef<Path>) -> Self {
        self.arg(name).arg(path.as_ref())
    }

    /// `--pump I|II|III`.
    pub fn pump(self, preset: &str) -> Self {
        self.flag("--pump", preset)
    }

    /// `--p0-kpa P`.
    pub fn p0_kpa(self, p: impl Display) -> Self {
        self.flag("--p0-kpa", p)
    }

    /// `--freq-hz F`.
    pub fn freq_hz(self, f: impl Display) -> Self {
        self.flag("--freq-hz", f)
    }

    /// `--duration T` (`6`, `12s`, `2min`, `0.02h`).
    pub fn duration(self, t: impl Display) -> Self {
        self.flag("--duration", t)
    }

    /// `--seed N`.
    pub fn seed(self, n: u64) -> Self {
        self.flag("--seed", n)
    }

    /// `--e-kpa E`: the simulated pump's true Young modulus.
    pub fn e_kpa(self, e: impl Display) -> Self {
        self.flag("--e-kpa", e)
    }

    /// `--target-q-ul-s Q`: a flow-rate setpoint.
    pub fn target_q_ul_s(self, q: impl Display) -> Self {
        self.flag("--target-q-ul-s", q)
    }

    /// `--start-time RFC3339`.
    pub fn start_time(self, t: &str) -> Self {
        self.flag("--start-time", t)
    }

    /// `--plan PLAN.toml`.
    pub fn plan(self, path: impl AsRef<Path>) -> Self {
        self.path("--plan", path)
    }

    /// `--output FILE.mcap`.
    pub fn output(self, path: impl AsRef<Path>) -> Self {
        self.path("--output", path)
    }

    /// `--overwrite`.
    pub fn overwrite(self) -> Self {
        self.arg("--overwrite")
    }

    /// `--quiet`.
    pub fn quiet(self) -> Self {
        self.arg("--quiet")
    }

    /// `--json`.
    pub fn json(self) -> Self {
        self.arg("--json")
    }

    /// The argument list.
    pub fn to_args(&self) -> Vec<OsString> {
        self.args.clone()
    }

    /// The binary under test with these arguments.
    pub fn command(&self) -> Command {
        let mut c = bin();
        c.args(&self.args);
        c
    }

    /// Runs it to the end: its exit status, stdout and stderr.
    pub fn run(&self) -> Output {
        self.command().output().unwrap()
    }
}
