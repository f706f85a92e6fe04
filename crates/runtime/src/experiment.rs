//! Experiment plans: `run --plan PLAN.toml`, an ordered list of segments run back to back
//! into one recording.
//!
//! The file (its keys are a public interface):
//!
//! ```toml
//! pump = "III"              # optional: the preset of the host's nominal pump
//! order = "shuffled"        # "in_order" (default), "reversed" or "shuffled"
//! seed = 7                  # the shuffle's seed (default 1)
//! rezero = false            # a new zero reading before every segment after the first
//!                           # (default false; a [grid] or [[segment]] table may say
//!                           # otherwise for its own segments)
//! [grid]                    # every p0 with every f, p0 outermost
//! p0_kpa = [20, 30, 40]
//! f_hz = [1, 2, 3, 5, 8]
//! cycles = 8                # per segment, after its settle cycles
//! settle_cycles = 2         # left out of the segment's averages
//! ```
//!
//! or `[[segment]]` tables with the same keys (each value a number or a list; lists
//! expand as in `[grid]`), `duration_s` (the segment's whole length, warm-up and settle
//! cycles included) in place of `cycles`, `target_q_ul_s` (a flow-rate setpoint) in place
//! of `f_hz`, `steps = [[1, 1, 0], …]` for a segment's own step table, and `rezero` (a
//! new zero reading before the table's segments, in place of the top-level one). A file gives
//! `[grid]` or `[[segment]]` tables, not both.
//!
//! [`parse`] checks the file's own ranges; what depends on the unit and the link (the
//! pressure limit, the samples per step, the disk) is checked by the caller with the
//! single run's checks, for every segment, before anything is opened.

use pumpbench_model::{pump::Preset, sequence::Sequence};
use rand::{seq::SliceRandom, SeedableRng};
use serde::Deserialize;

/// Most segments a plan may expand to.
pub const MAX_SEGMENTS: usize = 10_000;
/// Largest `cycles` per segment.
pub const MAX_CYCLES: u32 = 1_000_000;
/// Largest `settle_cycles` per segment.
pub const MAX_SETTLE_CYCLES: u32 = 10_000;
/// `cycles` when neither it nor `duration_s` is given.
pub const DEFAULT_CYCLES: u32 = 8;
/// `settle_cycles` when not given (the single run leaves out its first cycle too).
pub const DEFAULT_SETTLE_CYCLES: u32 = 1;

/// A plan file that cannot be used.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum PlanFileError {
    /// Not TOML, an unknown key, or a value of the wrong type.
    #[error(transparent)]
    Toml(#[from] toml::de::Error),
    /// A value out of its range.
    #[error("`{key}` = {value} is out of range; allowed {allowed}")]
    Range {
        /// The key, with its table (`grid.f_hz`, `segment[2].cycles`).
        key: String,
        /// The value given.
        value: String,
        /// The allowed range.
        allowed: String,
    },
    /// A key that must be given is missing, or two keys that exclude each other are both
    /// given.
    #[error("{0}")]
    Keys(String),
}

/// A number or a list of numbers.
#[derive(Debug, Clone, Deserialize)]
#[serde(untagged)]
enum OneOrMany {
    One(f64),
    Many(Vec<f64>),
}

impl OneOrMany {
    fn values(&self) -> Vec<f64> {
        match self {
            OneOrMany::One(v) => vec![*v],
            OneOrMany::Many(v) => v.clone(),
        }
    }
}

/// The keys of `[grid]` and of every `[[segment]]`.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
struct SweepFile {
    p0_kpa: Option<OneOrMany>,
    f_hz: Option<OneOrMany>,
    target_q_ul_s: Option<OneOrMany>,
    cycles: Option<u32>,
    duration_s: Option<f64>,
    settle_cycles: Option<u32>,
    steps: Option<Vec<[i64; 3]>>,
    rezero: Option<bool>,
}

/// The file.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
struct PlanFile {
    pump: Option<Preset>,
    order: Option<Order>,
    seed: Option<u64>,
    rezero: Option<bool>,
    grid: Option<SweepFile>,
    segment: Option<Vec<SweepFile>>,
}

/// The order the expanded segments run in.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Order {
    /// As written (a grid: p0 outermost, then f).
    #[default]
    InOrder,
    /// Last first.
    Reversed,
    /// Shuffled with the plan's `seed`, so that drift is not confounded with the swept
    /// variable.
    Shuffled,
}

/// What a segment drives at.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum SegmentDrive {
    /// A step rate f, Hz.
    Freq {
        /// f, Hz.
        freq_hz: f64,
    },
    /// A flow-rate setpoint: f chosen from the model and trimmed from the measurement.
    TargetQ {
        /// The wanted Q_av, m³/s.
        q_av_m3_s: f64,
    },
}

/// How long a segment runs.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum SegmentLength {
    /// This many whole cycles after the settle cycles.
    Cycles(u32),
    /// This long in all (the warm-up period and the settle cycles included), s.
    Duration(f64),
}

/// One segment of an expanded plan (SI units).
#[derive(Debug, Clone, PartialEq)]
pub struct Segment {
    /// Supply pressure p0, Pa (None: the run's p0 from the flags or the config file).
    pub p0_pa: Option<f64>,
    /// f, or a setpoint (None: the run's f).
    pub drive: Option<SegmentDrive>,
    /// Its own step table (None: the run's).
    pub sequence: Option<Sequence>,
    /// How long it runs.
    pub length: SegmentLength,
    /// Whole cycles after its warm-up period left out of its averages.
    pub settle_cycles: u32,
    /// A new zero reading (lines vented) before it (the first segment's is the run's).
    pub rezero: bool,
}

impl Segment {
    /// Whole cycles averaged over, for a cycle period `cycle_s` (s): `cycles`, or what
    /// `duration_s` leaves after the warm-up period and the settle cycles (may be 0).
    pub fn cycles(&self, cycle_s: f64) -> u32 {
        match self.length {
            SegmentLength::Cycles(n) => n,
            SegmentLength::Duration(d) => {
                let whole = (d / cycle_s + 1e-9).floor() as i64;
                (whole - 1 - i64::from(self.settle_cycles)).clamp(0, i64::from(MAX_CYCLES)) as u32
            }
        }
    }
}

/// An expanded plan.
#[derive(Debug, Clone, PartialEq)]
pub struct ExperimentPlan {
    /// The nominal pump's preset, if the file names one.
    pub pump: Option<Preset>,
    /// The file's top-level `rezero` (every segment's default).
    pub rezero: bool,
    /// The segments in the order they run.
    pub segments: Vec<Segment>,
}

fn range(key: String, value: impl ToString, allowed: &str) -> PlanFileError {
    PlanFileError::Range {
        key,
        value: value.to_string(),
        allowed: allowed.to_string(),
    }
}

/// The values of a swept key, each checked against `(lo, hi]`.
fn values(
    table: &str,
    key: &str,
    v: &Option<OneOrMany>,
    lo: f64,
    hi: f64,
    unit: &str,
) -> Result<Option<Vec<f64>>, PlanFileError> {
    let Some(v) = v else { return Ok(None) };
    let list = v.values();
    if list.is_empty() {
        return Err(range(
            format!("{table}.{key}"),
            "[]",
            "a number or a list of at least one",
        ));
    }
    for (i, x) in list.iter().enumerate() {
        if !(x.is_finite() && *x > lo && *x <= hi) {
            let k = match v {
                OneOrMany::One(_) => format!("{table}.{key}"),
                OneOrMany::Many(_) => format!("{table}.{key}[{i}]"),
            };
            return Err(range(k, x, &format!("({lo}, {hi}] {unit}")));
        }
    }
    Ok(Some(list))
}

/// Expands one `[grid]` or `[[segment]]` table (p0 outermost, then f or the setpoint).
fn expand(
    table: &str,
    s: &SweepFile,
    rezero: bool,
    out: &mut Vec<Segment>,
) -> Result<(), PlanFileError> {
    let rezero = s.rezero.unwrap_or(rezero);
    let p0 = values(table, "p0_kpa", &s.p0_kpa, 0.0, 1000.0, "kPa")?;
    let f = values(table, "f_hz", &s.f_hz, 0.0, 1000.0, "Hz")?;
    let q = values(
        table,
        "target_q_ul_s",
        &s.target_q_ul_s,
        0.0,
        1000.0,
        "µL/s",
    )?;
    if f.is_some() && q.is_some() {
        return Err(PlanFileError::Keys(format!(
            "{table}: give `f_hz` or `target_q_ul_s`, not both"
        )));
    }
    if s.cycles.is_some() && s.duration_s.is_some() {
        return Err(PlanFileError::Keys(format!(
            "{table}: give `cycles` or `duration_s`, not both"
        )));
    }
    let length = match (s.cycles, s.duration_s) {
        (Some(n), _) if !(1..=MAX_CYCLES).contains(&n) => {
            return Err(range(
                format!("{table}.cycles"),
                n,
                &format!("[1, {MAX_CYCLES}]"),
            ))
        }
        (Some(n), _) => SegmentLength::Cycles(n),
        (None, Some(d)) if !(d.is_finite() && d > 0.0 && d <= 7.0 * 86_400.0) => {
            return Err(range(
                format!("{table}.duration_s"),
                d,
                "(0, 604800] s (7 days)",
            ))
        }
        (None, Some(d)) => SegmentLength::Duration(d),
        (None, None) => SegmentLength::Cycles(DEFAULT_CYCLES),
    };
    let settle_cycles = s.settle_cycles.unwrap_or(DEFAULT_SETTLE_CYCLES);
    if settle_cycles > MAX_SETTLE_CYCLES {
        return Err(range(
            format!("{table}.settle_cycles"),
            settle_cycles,
            &format!("[0, {MAX_SETTLE_CYCLES}]"),
        ));
    }
    let sequence = match &s.steps {
        None => None,
        Some(bits) => Some(Sequence::from_bits(bits).map_err(|e| {
            range(
                format!("{table}.steps"),
                format!("{bits:?}"),
                &format!("a table of [V1, C, V2] rows of 0 and 1 ({e})"),
            )
        })?),
    };
    let drives: Vec<Option<SegmentDrive>> = match (f, q) {
        (Some(f), _) => f
            .into_iter()
            .map(|freq_hz| Some(SegmentDrive::Freq { freq_hz }))
            .collect(),
        (None, Some(q)) => q
            .into_iter()
            .map(|q| {
                Some(SegmentDrive::TargetQ {
                    q_av_m3_s: q * pumpbench_model::constants::M3_PER_UL,
                })
            })
            .collect(),
        (None, None) => vec![None],
    };
    let p0s: Vec<Option<f64>> = match p0 {
        Some(p) => p.into_iter().map(|k| Some(k * 1e3)).collect(),
        None => vec![None],
    };
    for p0_pa in &p0s {
        for drive in &drives {
            if out.len() >= MAX_SEGMENTS {
                return Err(range(
                    "segments".into(),
                    format!("more than {MAX_SEGMENTS}"),
                    &format!("at most {MAX_SEGMENTS} after expanding the lists"),
                ));
            }
            out.push(Segment {
                p0_pa: *p0_pa,
                drive: *drive,
                sequence: sequence.clone(),
                length,
                settle_cycles,
                rezero,
            });
        }
    }
    Ok(())
}

/// Parses and expands a plan file's text (nothing else is read).
pub fn parse(text: &str) -> Result<ExperimentPlan, PlanFileError> {
    let file: PlanFile = toml::from_str(text)?;
    let rezero = file.rezero.unwrap_or(false);
    let mut segments = Vec::new();
    match (&file.grid, &file.segment) {
        (Some(_), Some(_)) => {
            return Err(PlanFileError::Keys(
                "give a [grid] table or [[segment]] tables, not both".into(),
            ))
        }
        (Some(g), None) => expand("grid", g, rezero, &mut segments)?,
        (None, Some(list)) => {
            for (i, s) in list.iter().enumerate() {
                expand(&format!("segment[{i}]"), s, rezero, &mut segments)?;
            }
        }
        (None, None) => {
            return Err(PlanFileError::Keys(
                "no segments: give a [grid] table or [[segment]] tables".into(),
            ))
        }
    }
    if segments.is_empty() {
        return Err(PlanFileError::Keys("no segments".into()));
    }
    if file.seed.is_some() && file.order != Some(Order::Shuffled) {
        return Err(PlanFileError::Keys(
            "`seed` goes with order = \"shuffled\"".into(),
        ));
    }
    match file.order.unwrap_or_default() {
        Order::InOrder => {}
        Order::Reversed => segments.reverse(),
        Order::Shuffled => {
            let mut rng = rand_pcg::Pcg64::seed_from_u64(file.seed.unwrap_or(1));
            segments.shuffle(&mut rng);
        }
    }
    Ok(ExperimentPlan {
        pump: file.pump,
        rezero,
        segments,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    const GRID: &str = r#"
pump = "III"
[grid]                # every p0 with every f, p0 outermost
p0_kpa = [20, 30, 40]
f_hz = [1, 2, 3, 5, 8]
cycles = 8            # per segment, after its settle cycles
settle_cycles = 2     # left out of the segment's averages
"#;

    fn pf(s: &Segment) -> (f64, f64) {
        let Some(SegmentDrive::Freq { freq_hz }) = s.drive else {
            panic!("{s:?}")
        };
        (s.p0_pa.unwrap_or(f64::NAN), freq_hz)
    }

    #[test]
    fn the_issue_s_grid_expands_p0_outermost() {
        let p = parse(GRID).unwrap();
        assert_eq!(p.pump, Some(Preset::III));
        assert_eq!(p.segments.len(), 15);
        let got: Vec<(f64, f64)> = p.segments.iter().map(pf).collect();
        assert_eq!(got[0], (20e3, 1.0));
        assert_eq!(got[4], (20e3, 8.0));
        assert_eq!(got[5], (30e3, 1.0));
        assert_eq!(got[14], (40e3, 8.0));
        for s in &p.segments {
            assert_eq!(s.length, SegmentLength::Cycles(8));
            assert_eq!(s.settle_cycles, 2);
            assert_eq!(s.sequence, None);
        }
    }

    #[test]
    fn reversed_and_shuffled_are_permutations_and_the_seed_decides() {
        let base = parse(GRID).unwrap().segments;
        let rev = parse(&GRID.replace("pump", "order = \"reversed\"\npump"))
            .unwrap()
            .segments;
        let mut r = rev.clone();
        r.reverse();
        assert_eq!(r, base);
        let shuf = |seed: u64| {
            parse(&GRID.replace(
                "pump",
                &format!("order = \"shuffled\"\nseed = {seed}\npump"),
            ))
            .unwrap()
            .segments
        };
        let (a, b, c) = (shuf(7), shuf(7), shuf(8));
        assert_eq!(a, b);
        assert_ne!(a, c);
        assert_ne!(a, base);
        let key = |v: &[Segment]| {
            let mut k: Vec<(u64, u64)> = v
                .iter()
                .map(pf)
                .map(|(p, f)| (p as u64, (f * 1e3) as u64))
                .collect();
            k.sort_unstable();
            k
        };
        assert_eq!(key(&a), key(&base));
    }

    #[test]
    fn segments_take_lists_setpoints_durations_and_their_own_table() {
        let p = parse(
            r#"
[[segment]]
p0_kpa = 30
f_hz = [2, 4]
duration_s = 20
[[segment]]
p0_kpa = 25
target_q_ul_s = 0.5
cycles = 12
settle_cycles = 0
steps = [[1, 1, 0], [0, 1, 1], [1, 0, 1]]
"#,
        )
        .unwrap();
        assert_eq!(p.segments.len(), 3);
        assert_eq!(pf(&p.segments[1]), (30e3, 4.0));
        assert_eq!(p.segments[0].length, SegmentLength::Duration(20.0));
        // 20 s at a 3 s cycle: 6 whole, less the warm-up period and one settle cycle.
        assert_eq!(p.segments[0].cycles(3.0), 4);
        let s = &p.segments[2];
        assert!(
            matches!(s.drive, Some(SegmentDrive::TargetQ { q_av_m3_s }) if (q_av_m3_s - 0.5e-9).abs() < 1e-15)
        );
        assert_eq!(s.sequence.as_ref().map(Sequence::len), Some(3));
        assert_eq!(s.settle_cycles, 0);
    }

    #[test]
    fn rezero_is_the_file_s_default_and_a_table_s_own() {
        let p = parse(
            "rezero = true\n[[segment]]\nf_hz = [2, 3]\n[[segment]]\nf_hz = 4\nrezero = false\n",
        )
        .unwrap();
        let got: Vec<bool> = p.segments.iter().map(|s| s.rezero).collect();
        assert_eq!(got, [true, true, false]);
        let p = parse("[grid]\nf_hz = [2, 3]\nrezero = true\n").unwrap();
        assert!(!p.rezero && p.segments.iter().all(|s| s.rezero));
        let p = parse("[grid]\nf_hz = [2, 3]\n").unwrap();
        assert!(p.segments.iter().all(|s| !s.rezero));
        assert!(parse("rezero = 1\n[grid]\nf_hz = 2\n").is_err());
    }

    #[test]
    fn bad_values_name_the_key_and_the_range() {
        let err = |text: &str| parse(text).unwrap_err().to_string();
        let e = err("[grid]\np0_kpa = [20, -3]\nf_hz = 2\n");
        assert!(
            e.contains("grid.p0_kpa[1]") && e.contains("(0, 1000] kPa"),
            "{e}"
        );
        let e = err("[[segment]]\nf_hz = 2\n[[segment]]\nf_hz = 2\ncycles = 0\n");
        assert!(e.contains("segment[1].cycles") && e.contains("[1, "), "{e}");
        let e = err("[grid]\nf_hz = 2\ntarget_q_ul_s = 1\n");
        assert!(e.contains("not both"), "{e}");
        let e = err("[grid]\nf_hz = 2\nspeed = 1\n");
        assert!(e.contains("speed"), "{e}");
        let e = err("order = \"sideways\"\n[grid]\nf_hz = 2\n");
        assert!(e.contains("sideways"), "{e}");
        let e = err("pump = \"IV\"\n[grid]\nf_hz = 2\n");
        assert!(e.contains("IV"), "{e}");
        let e = err("[grid]\nf_hz = []\n");
        assert!(e.contains("grid.f_hz"), "{e}");
        let e = err("seed = 3\n[grid]\nf_hz = 2\n");
        assert!(e.contains("shuffled"), "{e}");
        let e = err("[grid]\nf_hz = 2\nsteps = [[1, 2, 0]]\n");
        assert!(e.contains("grid.steps"), "{e}");
        let e = err("pump = \"I\"\n");
        assert!(e.contains("no segments"), "{e}");
        let e = err("[grid]\nf_hz = 2\nsettle_cycles = 20000\n");
        assert!(e.contains("grid.settle_cycles"), "{e}");
    }

    proptest::proptest! {
        /// Any text: a plan or an error, never a panic.
        #[test]
        fn any_text_is_a_plan_or_an_error(text in "\\PC{0,200}") {
            let _ = parse(&text);
        }
    }
}
