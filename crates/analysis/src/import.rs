//! Import of an oscilloscope capture (the CSV of Tektronix MSO/DPO 2000/3000/4000 scopes,
//! or a plain CSV with a header row) as a recording that `replay`, `fit` and `plot` accept.
//!
//! The capture holds the two ΔP sensors' output voltages (and, where recorded, a line
//! pressure transducer's) at the scope's rate. They are averaged down to at most 1 kHz,
//! turned into the ADC counts the unit would have sent (the default sensor chain: two
//! 40PC001B and ±100 kPa line transducers on a 12-bit 5 V ADC), cut into batches of 40, and
//! the step edges are placed from the phase of the pump's cycle found in the data: the
//! circular cross-correlation of the folded measured signal (the line pressure when given,
//! else ΔP) with the model's (its C line pressure, else its outlet Q) over one cycle. Its
//! uncertainty is the spread of the same estimate made cycle by cycle, ÷ √cycles.

use firmware_protocol::{SampleBatch, SampleCounts, UnitMicros};
use pumpbench_bench::sensor::{CH_LINES, CH_SENSOR_A, CH_SENSOR_B};
use pumpbench_host_core::{
    core::{CoreConfig, CoreError, HostCore, QavMode},
    events::EventBus,
    signal::chain::SensorChainSettings,
    table::line_states,
    topics::BalanceReading,
    Nanos,
};
use pumpbench_model::{
    pump::{Drive, ModelOptions, ParamError, Pump},
    sequence::Sequence,
    sim::{simulate, SimSettings},
};
use pumpbench_record::{
    inputs::{feed, CoreInput},
    recording::RecorderSubscriber,
    RecordError, Recorder, RecorderOptions, RunMetadata,
};
use std::{collections::BTreeMap, path::Path};

/// Samples per imported batch.
pub const BATCH_SAMPLES: usize = 40;
/// Longest imported sample period after averaging, s (the model's step).
pub const MAX_IMPORT_PERIOD_S: f64 = 1e-3;

/// Why an import failed.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum ImportError {
    /// The file is not a capture this reader understands.
    #[error("line {line}: {message}")]
    Format {
        /// 1-based line number.
        line: usize,
        /// What is wrong.
        message: String,
    },
    /// A channel named on the command line is not in the file.
    #[error("{flag} {name:?}: no such column; the file has {}", have.join(", "))]
    NoColumn {
        /// The flag.
        flag: &'static str,
        /// The name given.
        name: String,
        /// The columns.
        have: Vec<String>,
    },
    /// Too little data.
    #[error("the capture is too short: {0}")]
    TooShort(String),
    /// Model parameters.
    #[error(transparent)]
    Param(#[from] ParamError),
    /// The core refused the imported data.
    #[error(transparent)]
    Core(#[from] CoreError),
    /// Writing the recording.
    #[error(transparent)]
    Record(#[from] RecordError),
    /// A file could not be read.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: String,
        /// Why.
        source: std::io::Error,
    },
    /// A value of the input that no capture can have (a header field, a channel, a flag).
    #[error("{field} = {value}: {allowed}")]
    Invalid {
        /// The field, column or flag.
        field: String,
        /// The value found.
        value: String,
        /// What is allowed, or what is wrong.
        allowed: String,
    },
}

/// Most bytes of a capture (or a balance log) `import` reads: the file is held in memory
/// with its values (about 2 bytes of memory per byte of input).
pub const MAX_INPUT_BYTES: u64 = 1 << 30;
/// Most columns of a capture.
pub const MAX_COLUMNS: usize = 64;

/// Reads an input file whole, refusing what is not a regular file (a FIFO, a device such as
/// `/dev/zero`) and what is larger than [`MAX_INPUT_BYTES`] (checked while reading, so a
/// file that grows cannot pass either).
pub fn read_input(path: &Path, flag: &str) -> Result<Vec<u8>, ImportError> {
    use std::io::Read;
    let io = |source| ImportError::Io {
        path: path.display().to_string(),
        source,
    };
    let meta = std::fs::metadata(path).map_err(io)?;
    if !meta.is_file() {
        return Err(ImportError::Invalid {
            field: flag.to_string(),
            value: path.display().to_string(),
            allowed: "not a regular file (a folder, FIFO or device); give a capture file (or a Tektronix Save All folder as the capture)".into(),
        });
    }
    if meta.len() > MAX_INPUT_BYTES {
        return Err(ImportError::Invalid {
            field: flag.to_string(),
            value: format!("{} ({} bytes)", path.display(), meta.len()),
            allowed: format!("at most {MAX_INPUT_BYTES} bytes (1 GiB): split the capture"),
        });
    }
    let f = std::fs::File::open(path).map_err(io)?;
    let mut buf = Vec::with_capacity(meta.len() as usize);
    f.take(MAX_INPUT_BYTES + 1)
        .read_to_end(&mut buf)
        .map_err(io)?;
    if buf.len() as u64 > MAX_INPUT_BYTES {
        return Err(ImportError::Invalid {
            field: flag.to_string(),
            value: path.display().to_string(),
            allowed: format!("grew past {MAX_INPUT_BYTES} bytes while read"),
        });
    }
    Ok(buf)
}

/// Text from a file's bytes: a UTF-8 byte-order mark is dropped, UTF-16 with its mark
/// (a spreadsheet's "Unicode text") decoded, bytes that are not UTF-8 read as Latin-1
/// (a scope's `µ`), and line ends (CR LF, LF, CR alone) made LF.
pub fn decode_text(bytes: &[u8]) -> String {
    let text = match bytes {
        [0xEF, 0xBB, 0xBF, rest @ ..] => String::from_utf8_lossy(rest).into_owned(),
        [0xFF, 0xFE, rest @ ..] => {
            let u: Vec<u16> = rest
                .chunks_exact(2)
                .map(|c| u16::from_le_bytes([c[0], c[1]]))
                .collect();
            String::from_utf16_lossy(&u)
        }
        [0xFE, 0xFF, rest @ ..] => {
            let u: Vec<u16> = rest
                .chunks_exact(2)
                .map(|c| u16::from_be_bytes([c[0], c[1]]))
                .collect();
            String::from_utf16_lossy(&u)
        }
        _ => match std::str::from_utf8(bytes) {
            Ok(s) => s.to_string(),
            Err(_) => bytes.iter().map(|&b| char::from(b)).collect(),
        },
    };
    if text.contains('\r') {
        text.replace("\r\n", "\n").replace('\r', "\n")
    } else {
        text
    }
}

/// Reads a capture: a CSV file (Tektronix MSO/DPO, TDS1000/TDS2000 per channel, or plain),
/// or a Tektronix "Save All" folder (`ALL0000/F0000CH1.CSV`, …), whose channel files are
/// merged on their common time axis. A TDS per-channel file given alone brings its sibling
/// channels (`F0000CH2.CSV` beside `F0000CH1.CSV`).
pub fn read_capture(path: &Path) -> Result<Capture, ImportError> {
    let channel_files =
        |dir: &Path, prefix: Option<&str>| -> Result<Vec<std::path::PathBuf>, ImportError> {
            let mut v: Vec<std::path::PathBuf> = std::fs::read_dir(dir)
                .map_err(|source| ImportError::Io {
                    path: dir.display().to_string(),
                    source,
                })?
                .filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|p| {
                    let n = p
                        .file_name()
                        .map(|n| n.to_string_lossy().to_ascii_uppercase())
                        .unwrap_or_default();
                    tds_channel_of(&n).is_some()
                        && prefix.is_none_or(|pre| n.starts_with(&pre.to_ascii_uppercase()))
                })
                .collect();
            v.sort();
            Ok(v)
        };
    if path.is_dir() {
        let files = channel_files(path, None)?;
        if files.is_empty() {
            return Err(ImportError::Invalid {
                field: "FILE".into(),
                value: path.display().to_string(),
                allowed: "a folder holds no Tektronix channel files (F0000CH1.CSV, …)".into(),
            });
        }
        return merge_channel_files(&files);
    }
    let text = decode_text(&read_input(path, "FILE")?);
    let cap = parse_capture(&text)?;
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().to_ascii_uppercase())
        .unwrap_or_default();
    if cap.header_value("tds_layout").is_some() {
        if let (Some(_), Some(dir)) = (tds_channel_of(&name), path.parent()) {
            let prefix = &name[..name.rfind("CH").unwrap_or(0)];
            let dir = if dir.as_os_str().is_empty() {
                Path::new(".")
            } else {
                dir
            };
            let files = channel_files(dir, Some(prefix))?;
            if files.len() > 1 {
                return merge_channel_files(&files);
            }
        }
    }
    Ok(cap)
}

/// `F0000CH1.CSV` → `CH1` (upper-case names).
fn tds_channel_of(upper_name: &str) -> Option<String> {
    let stem = upper_name.strip_suffix(".CSV")?;
    let at = stem.rfind("CH")?;
    let ch = &stem[at..];
    (ch.len() > 2 && ch[2..].chars().all(|c| c.is_ascii_digit())).then(|| ch.to_string())
}

fn merge_channel_files(files: &[std::path::PathBuf]) -> Result<Capture, ImportError> {
    let mut out: Option<Capture> = None;
    for f in files {
        let text = decode_text(&read_input(f, "FILE")?);
        let mut cap = parse_capture(&text).map_err(|e| ImportError::Invalid {
            field: "FILE".into(),
            value: f.display().to_string(),
            allowed: e.to_string(),
        })?;
        // The channel's name: its Source setting, else the file's name.
        let upper = f
            .file_name()
            .map(|n| n.to_string_lossy().to_ascii_uppercase())
            .unwrap_or_default();
        if cap.columns.len() == 1 {
            if let Some(ch) = cap
                .header_value("Source")
                .map(str::to_string)
                .or_else(|| tds_channel_of(&upper))
            {
                cap.columns[0] = ch;
            }
        }
        match &mut out {
            None => out = Some(cap),
            Some(o) => {
                let same = o.t_s.len() == cap.t_s.len()
                    && o.t_s
                        .iter()
                        .zip(&cap.t_s)
                        .all(|(a, b)| (a - b).abs() <= 1e-9 + 1e-6 * a.abs());
                if !same {
                    return Err(ImportError::Invalid {
                        field: "FILE".into(),
                        value: f.display().to_string(),
                        allowed: format!(
                            "its time axis ({} samples) is not that of the first channel file ({} samples): channels of one capture must share their samples",
                            cap.t_s.len(),
                            o.t_s.len()
                        ),
                    });
                }
                for (c, v) in cap.columns.into_iter().zip(cap.values) {
                    if o.columns.iter().any(|x| x.eq_ignore_ascii_case(&c)) {
                        return Err(ImportError::Invalid {
                            field: "FILE".into(),
                            value: f.display().to_string(),
                            allowed: format!("channel {c} is in two files"),
                        });
                    }
                    o.columns.push(c);
                    o.values.push(v);
                }
            }
        }
    }
    out.ok_or_else(|| ImportError::TooShort("no channel file".into()))
}

/// Whether a row of cells is the TDS1000/TDS2000 layout: settings in the first three
/// cells (possibly empty), the time in the fourth, the value in the fifth.
fn is_tds_row(c: &[&str]) -> bool {
    c.len() >= 5
        && c[3].parse::<f64>().is_ok()
        && c[4].parse::<f64>().is_ok()
        && c[0].parse::<f64>().is_err()
}

/// The TDS1000/TDS2000 layout: every row `setting,value,unit,time,value[,]`.
fn parse_tds(text: &str) -> Result<Capture, ImportError> {
    let mut cap = Capture {
        header: vec![("tds_layout".into(), "1".into())],
        columns: vec!["CH".into()],
        values: vec![Vec::new()],
        ..Capture::default()
    };
    for (i, line) in text.lines().enumerate() {
        let c = cells(line);
        if c.iter().all(|x| x.is_empty()) {
            continue;
        }
        if c.len() < 5 {
            return Err(ImportError::Format {
                line: i + 1,
                message: format!(
                    "{} cells; the TDS layout has 5 (setting, value, unit, time, value)",
                    c.len()
                ),
            });
        }
        if !c[0].is_empty() {
            cap.header.push((c[0].to_string(), c[1].to_string()));
        }
        let t: f64 = c[3].parse().map_err(|_| ImportError::Format {
            line: i + 1,
            message: format!("time {:?} is not a number", c[3]),
        })?;
        if !t.is_finite() {
            return Err(ImportError::Format {
                line: i + 1,
                message: "non-finite time".into(),
            });
        }
        if cap.t_s.last().is_some_and(|&p| t <= p) {
            return Err(ImportError::Format {
                line: i + 1,
                message: format!("time {t} s does not increase"),
            });
        }
        cap.t_s.push(t);
        cap.values[0].push(c[4].parse::<f64>().unwrap_or(f64::NAN));
    }
    if let Some(src) = cap.header_value("Source").map(str::to_string) {
        cap.columns[0] = src;
    }
    if cap.t_s.len() < 2 {
        return Err(ImportError::TooShort(format!("{} samples", cap.t_s.len())));
    }
    Ok(cap)
}

/// A parsed capture.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Capture {
    /// The header block's `Key,Value` rows (Tektronix), in file order.
    pub header: Vec<(String, String)>,
    /// Column names after the time column (CH1, CH2, … or the plain CSV's names).
    pub columns: Vec<String>,
    /// Time of each sample, s.
    pub t_s: Vec<f64>,
    /// Values per column, in the file's vertical unit (V).
    pub values: Vec<Vec<f64>>,
}

impl Capture {
    /// The header value for `key` (case-insensitive).
    pub fn header_value(&self, key: &str) -> Option<&str> {
        self.header
            .iter()
            .find(|(k, _)| k.eq_ignore_ascii_case(key))
            .map(|(_, v)| v.as_str())
    }

    /// The values of column `name` (case-insensitive).
    pub fn column(&self, name: &str) -> Option<&[f64]> {
        self.columns
            .iter()
            .position(|c| c.eq_ignore_ascii_case(name))
            .map(|i| self.values[i].as_slice())
    }
}

const TIME_NAMES: [&str; 4] = ["time", "t_s", "time_s", "t"];

fn cells(line: &str) -> Vec<&str> {
    // At most MAX_COLUMNS + 2 cells: a row of millions of commas costs no more.
    line.split(',')
        .take(MAX_COLUMNS + 2)
        .map(|c| c.trim().trim_matches('"'))
        .collect()
}

/// Parses a Tektronix CSV (a `Key,Value` header block, then a `TIME,CH1,…` row and the
/// samples) or a plain CSV whose first row names the columns, time first (`TIME`, `t_s`,
/// `time_s` or `t`, in s).
pub fn parse_capture(text: &str) -> Result<Capture, ImportError> {
    let text = text.strip_prefix('\u{feff}').unwrap_or(text);
    if let Some(first) = text.lines().find(|l| !l.trim().is_empty()) {
        if is_tds_row(&cells(first)) {
            return parse_tds(text);
        }
    }
    let mut cap = Capture::default();
    let mut lines = text.lines().enumerate();
    // The header: rows up to the column-name row.
    let mut names_row = None;
    for (i, line) in lines.by_ref() {
        let c = cells(line);
        if c.iter().all(|x| x.is_empty()) {
            continue;
        }
        if TIME_NAMES.iter().any(|n| c[0].eq_ignore_ascii_case(n)) {
            names_row = Some((i, c.iter().map(|s| s.to_string()).collect::<Vec<_>>()));
            break;
        }
        if c[0].parse::<f64>().is_ok() {
            return Err(ImportError::Format {
                line: i + 1,
                message: "samples before a column-name row (TIME,CH1,… or t_s,…)".into(),
            });
        }
        cap.header
            .push((c[0].to_string(), c.get(1).unwrap_or(&"").to_string()));
    }
    let Some((row, names)) = names_row else {
        return Err(ImportError::Format {
            line: 1,
            message: "no column-name row starting with TIME (Tektronix) or t_s / time".into(),
        });
    };
    let names: Vec<String> = names.into_iter().take_while(|n| !n.is_empty()).collect();
    if names.len() > MAX_COLUMNS + 1 {
        return Err(ImportError::Format {
            line: row + 1,
            message: format!(
                "more than {MAX_COLUMNS} columns; a capture has at most {MAX_COLUMNS} channels beside its time"
            ),
        });
    }
    if names.len() < 2 {
        return Err(ImportError::Format {
            line: row + 1,
            message: "no channel column after the time column".into(),
        });
    }
    cap.columns = names[1..].to_vec();
    cap.values = vec![Vec::new(); cap.columns.len()];
    let mut in_order = true;
    let mut line_of: Vec<usize> = Vec::new();
    for (i, line) in lines {
        let c = cells(line);
        if c.iter().all(|x| x.is_empty()) {
            continue;
        }
        if c.len() < names.len() {
            return Err(ImportError::Format {
                line: i + 1,
                message: format!("{} cells, the header names {}", c.len(), names.len()),
            });
        }
        let num = |s: &str| -> Result<f64, ImportError> {
            s.parse::<f64>().map_err(|_| ImportError::Format {
                line: i + 1,
                message: format!("{s:?} is not a number"),
            })
        };
        let t = num(c[0])?;
        if !t.is_finite() {
            return Err(ImportError::Format {
                line: i + 1,
                message: "non-finite time".into(),
            });
        }
        if cap.t_s.last().is_some_and(|&p| t <= p) {
            in_order = false;
        }
        cap.t_s.push(t);
        line_of.push(i + 1);
        for (k, v) in cap.values.iter_mut().enumerate() {
            // Scopes write clipped samples as out-of-range markers; keep them as NaN.
            v.push(c[k + 1].parse::<f64>().unwrap_or(f64::NAN));
        }
    }
    if cap.t_s.len() < 2 {
        return Err(ImportError::TooShort(format!("{} samples", cap.t_s.len())));
    }
    if !in_order {
        // Rows by time, whatever their order in the file (a merged or re-sorted export).
        let mut order: Vec<usize> = (0..cap.t_s.len()).collect();
        order.sort_by(|&x, &y| cap.t_s[x].total_cmp(&cap.t_s[y]).then(x.cmp(&y)));
        for w in order.windows(2) {
            if cap.t_s[w[0]] == cap.t_s[w[1]] {
                return Err(ImportError::Format {
                    line: line_of[w[0].max(w[1])],
                    message: format!(
                        "time {} s does not increase: line {} has it too",
                        cap.t_s[w[1]],
                        line_of[w[0].min(w[1])]
                    ),
                });
            }
        }
        cap.t_s = order.iter().map(|&k| cap.t_s[k]).collect();
        for v in &mut cap.values {
            *v = order.iter().map(|&k| v[k]).collect();
        }
    }
    Ok(cap)
}

/// Where the imported run's Q_av comes from.
#[derive(Debug, Clone, PartialEq)]
pub enum QavSource {
    /// Given, m³/s.
    Given(f64),
    /// Balance readings: (time on the capture's axis, s; mass, kg).
    Balance(Vec<(f64, f64)>),
}

/// What the user says about the capture.
#[derive(Debug, Clone)]
pub struct ImportSpec {
    /// Column of sensor a (upstream).
    pub sensor_a: String,
    /// Column of sensor b.
    pub sensor_b: String,
    /// Column of the chamber line C's transducer, if recorded.
    pub line_c: Option<String>,
    /// The pump (the host's nominal model).
    pub pump: Pump,
    /// p0, Pa.
    pub p0_pa: f64,
    /// Step rate, Hz.
    pub freq_hz: f64,
    /// Q_av.
    pub q_av: QavSource,
    /// ΔP's zero.
    pub zero: ZeroSpec,
}

/// How ΔP's zero (the sensors' offsets at rest: their own offsets and the water columns'
/// heads) is known.
#[derive(Debug, Clone, PartialEq)]
pub enum ZeroSpec {
    /// Measured: each channel's mean volts with the pump stopped (or the lines vented),
    /// from a stretch of the capture or a separate no-flow capture; `from` says which.
    Measured {
        /// Sensor a, V.
        a_v: f64,
        /// Sensor b, V.
        b_v: f64,
        /// The chamber line's transducer, V (if recorded).
        c_v: Option<f64>,
        /// `capture_window` or `no_flow_capture`.
        from: &'static str,
    },
    /// A known offset of ΔP = P_a − P_b at rest, Pa.
    OffsetPa(f64),
    /// Estimated from the pumping data: the folded ΔP regressed on the nominal model's
    /// folded outlet flow, ΔP(φ) = a·Q(φ) + offset (a nuisance parameter of the import).
    Estimate,
}

/// The zero the import used.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct ZeroUsed {
    /// `capture_window`, `no_flow_capture`, `given` or `estimated`.
    pub source: &'static str,
    /// ΔP's offset at rest removed from the data, Pa.
    pub delta_p_offset_pa: f64,
    /// Its standard error, Pa (estimated zeros).
    pub delta_p_offset_stderr_pa: Option<f64>,
}

/// An imported capture, ready to record.
#[derive(Debug, Clone)]
pub struct Imported {
    /// The core configuration.
    pub cfg: CoreConfig,
    /// The core's inputs (steps and batches, in time order; balance readings included).
    pub inputs: Vec<CoreInput>,
    /// Balance readings on the run's time axis: (t_s, kg).
    pub balance: Vec<(f64, f64)>,
    /// Time of the first table-cycle start (step 1's edge) at or after the capture's first
    /// sample, on the capture's time axis, s.
    pub phase_s: f64,
    /// Its standard error, s (cycle-by-cycle spread ÷ √cycles).
    pub phase_stderr_s: f64,
    /// Cycles the phase was estimated from.
    pub phase_cycles: usize,
    /// What the phase was found from: "line_c" (the C line pressure chose the step, ΔP
    /// near it gave the phase) or "delta_p".
    pub phase_from: &'static str,
    /// Sample period after averaging, s.
    pub sample_period_s: f64,
    /// The zero used.
    pub zero: ZeroUsed,
    /// Things the user should know (the balance log's span, an estimated zero, …).
    pub warnings: Vec<String>,
}

/// The model's signal over one steady cycle at step `dt`: the C line pressure (Pa) or the
/// outlet Q (m³/s), phase 0 at step 1's edge.
fn model_cycle(pump: &Pump, drive: &Drive, dt: f64, line: bool) -> Result<Vec<f64>, ImportError> {
    let r = simulate(
        pump,
        drive,
        &ModelOptions::default(),
        &SimSettings {
            cycles: 1,
            settle_cycles: 2,
            dt_s: dt,
        },
    )?;
    let n = ((r.t_end_s - r.t_start_s) / dt).round() as usize;
    Ok(r.samples
        .iter()
        .take(n.max(1))
        .map(|s| {
            if line {
                s.membranes[1].line_pressure_pa
            } else {
                s.q_out_m3_s
            }
        })
        .collect())
}

/// Bins of the coarse search of [`best_lag`]: above this, the fold is averaged down to it
/// first and the lag refined at full resolution near the coarse peak.
pub const COARSE_BINS: usize = 512;

/// The lag (bins) maximising Σ_b f(b)·m(b − lag), refined by a parabola; `around`: only lags
/// within ± of the centre. Coarse to fine: with more than [`COARSE_BINS`] bins the search
/// runs on the folds averaged by 8 (recursively), then at full resolution within ±2 coarse
/// bins of the coarse peak, so its cost grows linearly with the bins (33 lags of n
/// products per level, levels shrinking by 8), not as their square.
fn best_lag(f: &[f64], m: &[f64], around: Option<(f64, usize)>) -> Option<f64> {
    let n = m.len();
    if n < 3 || f.len() != n {
        return None;
    }
    if n > COARSE_BINS {
        let r = 8;
        let nc = n.div_ceil(r);
        let down = |v: &[f64]| -> Vec<f64> {
            (0..nc)
                .map(|i| {
                    let s = &v[i * r..((i + 1) * r).min(n)];
                    let fin: Vec<f64> = s.iter().copied().filter(|x| x.is_finite()).collect();
                    if fin.is_empty() {
                        f64::NAN
                    } else {
                        fin.iter().sum::<f64>() / fin.len() as f64
                    }
                })
                .collect()
        };
        let coarse_around = around.map(|(c, w)| (c / r as f64, (w / r).max(1)));
        let lc = best_lag(&down(f), &down(m), coarse_around)?;
        return best_lag_direct(f, m, Some((lc * r as f64, 2 * r)));
    }
    best_lag_direct(f, m, around)
}

fn best_lag_direct(f: &[f64], m: &[f64], around: Option<(f64, usize)>) -> Option<f64> {
    let n = m.len();
    if n < 3 || f.len() != n {
        return None;
    }
    let fin = f.iter().filter(|v| v.is_finite()).count().max(1);
    let mf = f.iter().filter(|v| v.is_finite()).sum::<f64>() / fin as f64;
    let mm = m.iter().filter(|v| v.is_finite()).sum::<f64>() / n as f64;
    let c = |lag: usize| -> f64 {
        (0..n)
            .filter(|b| f[*b].is_finite() && m[(b + n - lag) % n].is_finite())
            .map(|b| (f[b] - mf) * (m[(b + n - lag) % n] - mm))
            .sum()
    };
    let lags: Vec<usize> = match around {
        None => (0..n).collect(),
        Some((centre, w)) => {
            let c0 = centre.round() as i64;
            let w = w.min(n / 2) as i64;
            (-w..=w)
                .map(|d| (c0 + d).rem_euclid(n as i64) as usize)
                .collect()
        }
    };
    let (best, _) = lags
        .iter()
        .map(|&l| (l, c(l)))
        .max_by(|a, b| a.1.total_cmp(&b.1))?;
    let (y0, y1, y2) = (c((best + n - 1) % n), c(best), c((best + 1) % n));
    let den = y0 - 2.0 * y1 + y2;
    let d = if den < 0.0 {
        0.5 * (y0 - y2) / den
    } else {
        0.0
    };
    Some(best as f64 + d.clamp(-0.5, 0.5))
}

/// Builds the core's inputs for `cap` as `spec` describes it: the capture checked, its
/// samples averaged to at most [`MAX_IMPORT_PERIOD_S`], the step phase found by correlation
/// with the nominal model ([`Phase::find`]), ΔP's zero ([`find_zero`]), then the step
/// edges, the batches and the balance's readings in time order.
pub fn import(cap: &Capture, spec: &ImportSpec) -> Result<Imported, ImportError> {
    let col = |flag: &'static str, name: &str| {
        cap.column(name).ok_or_else(|| ImportError::NoColumn {
            flag,
            name: name.to_string(),
            have: cap.columns.clone(),
        })
    };
    let a = col("--sensor-a", &spec.sensor_a)?;
    let b = col("--sensor-b", &spec.sensor_b)?;
    let c = spec
        .line_c
        .as_deref()
        .map(|n| col("--line-c", n))
        .transpose()?;
    let drive = Drive {
        p0_pa: spec.p0_pa,
        freq_hz: spec.freq_hz,
        sequence: Sequence::default(),
    };
    drive.validate()?;
    spec.pump.validate()?;
    let dt_scope = check_capture(cap, spec, &drive, [Some(a), Some(b), c])?;
    let av = Averaged::new(cap, a, b, c, dt_scope);
    let (n, dt, t0) = (av.n, av.dt, av.t0);
    let chain = SensorChainSettings::default();
    let mut warnings = Vec::new();
    let t = |i: usize| t0 + i as f64 * dt;
    // The phase.
    let cycle_s = drive.sequence.len() as f64 / drive.freq_hz;
    let fold = Fold {
        bins: (cycle_s / dt).round() as usize,
        dt,
        cycle_s,
    };
    let bins = fold.bins;
    let cycles_in = (n as f64 * dt / cycle_s).floor() as usize;
    if cycles_in < 3 {
        return Err(ImportError::TooShort(format!(
            "{:.3} s holds {cycles_in} cycles of {cycle_s:.3} s; at least 3 are needed",
            n as f64 * dt
        )));
    }
    // ΔP with the nominal sensor offsets (the zero is found or applied below).
    let dp_raw: Vec<f64> = av
        .va
        .iter()
        .zip(&av.vb)
        .map(|(x, y)| chain.sensor_a.pa_from_volts(*x) - chain.sensor_b.pa_from_volts(*y))
        .collect();
    let signal: Vec<f64> = match &av.vc {
        Some(c) => c.iter().map(|v| chain.lines[1].pa_from_volts(*v)).collect(),
        None => dp_raw.clone(),
    };
    let model = model_cycle(&spec.pump, &drive, cycle_s / bins as f64, av.vc.is_some())?;
    // The model's outlet flow over a cycle: what ΔP follows.
    let model_q = if av.vc.is_some() {
        model_cycle(&spec.pump, &drive, cycle_s / bins as f64, false)?
    } else {
        model.clone()
    };
    let phase = Phase::find(
        &fold,
        &signal,
        &dp_raw,
        &model,
        &model_q,
        av.vc.is_some(),
        cycles_in,
        &mut warnings,
    )?;
    let lag = phase.lag;
    let zero = find_zero(
        spec,
        &chain,
        &fold,
        &dp_raw,
        &model_q,
        lag,
        cycles_in,
        &mut warnings,
    )?;
    // The zero as the core takes it from `run`: a vented batch before the run (40 samples,
    // dithered between neighbouring counts so their mean is the zero to 1/40 count).
    let zero_volts: [f64; 3] = match &spec.zero {
        ZeroSpec::Measured { a_v, b_v, c_v, .. } => [
            *a_v,
            *b_v,
            c_v.unwrap_or_else(|| chain.lines[1].volts_from_pa(0.0)),
        ],
        _ => [
            chain.sensor_a.volts_from_pa(zero.delta_p_offset_pa),
            chain.sensor_b.volts_from_pa(0.0),
            chain.lines[1].volts_from_pa(0.0),
        ],
    };
    // Step 1's edge: model phase 0 sits at capture bin `lag`.
    let phase_rel = lag / bins as f64 * cycle_s;
    let phase_s = t0 + phase_rel;
    // The run: the warm-up edge at the first table start, the table one period later;
    // samples before the warm-up edge are not fed (the core would take them for a zero
    // reading with the lines vented).
    let t_warm = phase_s;
    let i_first = ((t_warm - t0) / dt).ceil().max(0.0) as usize;
    let t_end = t(n - 1);
    let edges = step_edges(&drive, t0, t_warm, t_end);
    let mask = (1u8 << CH_SENSOR_A)
        | (1u8 << CH_SENSOR_B)
        | av.vc.as_ref().map_or(0, |_| 1u8 << CH_LINES[1]);
    let batches = sample_batches(&av, &chain, zero_volts, t_warm, i_first)?;
    let (q_av, balance) = balance_q_av(spec, t_warm, t_end, cycle_s, &mut warnings)?;
    let mut all_inputs: Vec<(f64, u8, CoreInput)> = edges
        .into_iter()
        .map(|(tt, x)| (tt, 0, x))
        .chain(batches.into_iter().map(|(tt, x)| (tt, 1, x)))
        .chain(balance.iter().map(|(tb, kg)| {
            (
                tb + t_warm,
                2,
                CoreInput::Reading(BalanceReading {
                    t_s: *tb,
                    mass_g: kg * 1e3,
                    stable: true,
                    raw_line: format!("{:.4} g", kg * 1e3),
                }),
            )
        }))
        .collect();
    all_inputs.sort_by(|x, y| x.0.total_cmp(&y.0).then(x.1.cmp(&y.1)));
    // The capture's own sample period (not a whole rate in Hz) sets the gap, the
    // decimation and the model's step.
    let mut cfg = CoreConfig::new(spec.pump.clone(), drive, 1000, q_av);
    cfg.chain = chain;
    cfg.channel_mask = mask;
    cfg.calibrator.max_sample_gap_s = 50.0 * dt;
    cfg.decimate = ((0.01 / dt).round() as u32).max(1);
    cfg.model_step_s = dt.min(1e-3);
    Ok(Imported {
        cfg,
        inputs: all_inputs.into_iter().map(|(_, _, x)| x).collect(),
        balance,
        phase_s: phase_s + if phase_s < t0 { cycle_s } else { 0.0 },
        phase_stderr_s: phase.spread / (phase.lags as f64).sqrt() * dt,
        phase_cycles: phase.lags,
        phase_from: if av.vc.is_some() { "line_c" } else { "delta_p" },
        sample_period_s: dt,
        zero,
        warnings,
    })
}

/// The capture's sample interval from its time column, s, after checking it (at least 4
/// samples a step), the header's Sample Interval and Record Length, and each channel used
/// (`channels`: sensor a, sensor b, the C line): finite in half its samples, varying, within
/// the sensors' output range.
fn check_capture(
    cap: &Capture,
    spec: &ImportSpec,
    drive: &Drive,
    channels: [Option<&[f64]>; 3],
) -> Result<f64, ImportError> {
    let [a, b, c] = channels;
    let dt_scope = (cap.t_s[cap.t_s.len() - 1] - cap.t_s[0]) / (cap.t_s.len() - 1) as f64;
    if !(dt_scope > 0.0 && dt_scope.is_finite()) {
        return Err(ImportError::TooShort("no time span".into()));
    }
    let step_s = 1.0 / drive.freq_hz;
    if dt_scope > step_s / 4.0 {
        return Err(ImportError::Invalid {
            field: "the capture's sample interval".into(),
            value: format!("{dt_scope} s (from its time column)"),
            allowed: format!(
                "at least 4 samples a step are needed: at --freq-hz {} a step is {step_s} s, so the interval must be at most {} s",
                drive.freq_hz,
                step_s / 4.0
            ),
        });
    }
    if let Some(v) = cap.header_value("Sample Interval") {
        let hv: Option<f64> = v.trim().parse().ok();
        match hv {
            Some(h) if h > 0.0 && h.is_finite() && (h / dt_scope - 1.0).abs() < 0.1 => {}
            _ => {
                return Err(ImportError::Invalid {
                    field: "the header's Sample Interval".into(),
                    value: format!("{v:?}"),
                    allowed: format!(
                        "a positive number of seconds within 10 % of the time column's spacing ({dt_scope} s)"
                    ),
                })
            }
        }
    }
    if let Some(v) = cap.header_value("Record Length") {
        match v.trim().parse::<f64>() {
            Ok(l) if l >= 1.0 && l.is_finite() && l <= 1e10 => {}
            _ => {
                return Err(ImportError::Invalid {
                    field: "the header's Record Length".into(),
                    value: format!("{v:?}"),
                    allowed: "a positive number of samples".into(),
                })
            }
        }
    }
    // Each channel used must hold finite, varying values.
    for (flag, name, v) in [
        ("--sensor-a", spec.sensor_a.as_str(), a),
        ("--sensor-b", spec.sensor_b.as_str(), b),
        ("--line-c", spec.line_c.as_deref().unwrap_or(""), c),
    ] {
        let Some(v) = v else { continue };
        let fin: Vec<f64> = v.iter().copied().filter(|x| x.is_finite()).collect();
        if fin.len() * 2 < v.len() {
            return Err(ImportError::Invalid {
                field: format!("{flag} {name:?}"),
                value: format!("{} of {} samples finite", fin.len(), v.len()),
                allowed: "a channel must hold numbers in at least half its samples (clipped or missing samples are not numbers)".into(),
            });
        }
        let (lo, hi) = fin
            .iter()
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(l, h), x| {
                (l.min(*x), h.max(*x))
            });
        if hi - lo < 1e-6 {
            return Err(ImportError::Invalid {
                field: format!("{flag} {name:?}"),
                value: format!("constant {lo} V"),
                allowed:
                    "a sensor channel varies with the pump's cycle; check the column and the probe"
                        .into(),
            });
        }
        if lo < -1.0 || hi > 6.0 {
            return Err(ImportError::Invalid {
                field: format!("{flag} {name:?}"),
                value: format!("[{lo}, {hi}] V"),
                allowed: "the sensors' outputs lie in [0, 5] V (a 5 V supply): check the column, the probe attenuation and the vertical units".into(),
            });
        }
    }
    Ok(dt_scope)
}

/// The capture averaged k scope samples per imported sample, k such that the period is a
/// whole number of µs of at most [`MAX_IMPORT_PERIOD_S`].
struct Averaged {
    /// Sensor a's, sensor b's and the C line's volts per imported sample.
    va: Vec<f64>,
    vb: Vec<f64>,
    vc: Option<Vec<f64>>,
    /// Imported samples.
    n: usize,
    /// Their period, µs and s.
    period_us: u32,
    dt: f64,
    /// The capture's first time, s.
    t0: f64,
}

impl Averaged {
    fn new(cap: &Capture, a: &[f64], b: &[f64], c: Option<&[f64]>, dt_scope: f64) -> Self {
        let k = ((MAX_IMPORT_PERIOD_S / dt_scope).floor() as usize).max(1);
        let period_us = (k as f64 * dt_scope * 1e6).round().max(1.0) as u32;
        let mean = |v: &[f64], i: usize| {
            let s = &v[i * k..((i + 1) * k).min(v.len())];
            let f: Vec<f64> = s.iter().copied().filter(|x| x.is_finite()).collect();
            if f.is_empty() {
                f64::NAN
            } else {
                f.iter().sum::<f64>() / f.len() as f64
            }
        };
        let n = cap.t_s.len() / k;
        Averaged {
            va: (0..n).map(|i| mean(a, i)).collect(),
            vb: (0..n).map(|i| mean(b, i)).collect(),
            vc: c.map(|c| (0..n).map(|i| mean(c, i)).collect()),
            n,
            period_us,
            dt: f64::from(period_us) * 1e-6,
            t0: cap.t_s[0],
        }
    }
}

/// Folds a signal over the cycle: `bins` bins of the cycle's phase.
struct Fold {
    bins: usize,
    /// The samples' period, s.
    dt: f64,
    cycle_s: f64,
}

impl Fold {
    /// The mean of `sig`'s finite samples `from..to` in each phase bin (NaN: none).
    fn of(&self, sig: &[f64], from: usize, to: usize) -> Vec<f64> {
        let (bins, dt, cycle_s) = (self.bins, self.dt, self.cycle_s);
        let mut s = vec![0.0; bins];
        let mut m = vec![0u32; bins];
        for (i, v) in sig.iter().enumerate().take(to).skip(from) {
            if v.is_finite() {
                let b = ((i as f64 * dt / cycle_s).fract() * bins as f64) as usize % bins;
                s[b] += v;
                m[b] += 1;
            }
        }
        s.iter()
            .zip(&m)
            .map(|(s, m)| if *m > 0 { s / f64::from(*m) } else { f64::NAN })
            .collect::<Vec<f64>>()
    }

    /// Samples per cycle.
    fn per_cycle(&self) -> usize {
        (self.cycle_s / self.dt).round() as usize
    }
}

/// The step phase: where the model's phase 0 sits in the capture, and how much it moves
/// from cycle to cycle.
struct Phase {
    /// The capture bin of model phase 0 (fractional).
    lag: f64,
    /// Cycles whose own lag was found.
    lags: usize,
    /// The cycles' lags' standard deviation, bins (NaN: fewer than 2).
    spread: f64,
}

impl Phase {
    /// The phase of `signal` (the C line's pressure, or ΔP without it) against `model`,
    /// refined on ΔP against the model's outlet flow `model_q` with the C line; then each
    /// of the `cycles` cycles' own lag on ΔP.
    #[allow(
        clippy::too_many_arguments,
        reason = "the stages' inputs, each used once"
    )]
    fn find(
        fold: &Fold,
        signal: &[f64],
        dp_raw: &[f64],
        model: &[f64],
        model_q: &[f64],
        line_c: bool,
        cycles: usize,
        warnings: &mut Vec<String>,
    ) -> Result<Phase, ImportError> {
        let (bins, cycle_s) = (fold.bins, fold.cycle_s);
        let n = dp_raw.len();
        let lag_signal = best_lag(&fold.of(signal, 0, n), model, None)
            .ok_or_else(|| ImportError::TooShort("no cycle to correlate".into()))?;
        // With the C line: its pressure tells which step is which (ΔP's cycle has six
        // similar steps), and ΔP, within half a step of it, gives the phase the fit needs.
        // The line pressure alone would put the edges where the nominal model's line
        // rises, not where the bench's did: a transducer at the valves, other tubing or a
        // slower line shift it by milliseconds, which move E by tens of percent.
        let lag = if line_c {
            let l = best_lag(
                &fold.of(dp_raw, 0, n),
                model_q,
                Some((lag_signal, bins / 12)),
            )
            .ok_or_else(|| ImportError::TooShort("no cycle to correlate".into()))?;
            let mut d = (l - lag_signal) / bins as f64 * cycle_s;
            if d > cycle_s / 2.0 {
                d -= cycle_s;
            }
            if d < -cycle_s / 2.0 {
                d += cycle_s;
            }
            if d.abs() > 0.002 {
                warnings.push(format!(
                    "the chamber line's pressure (--line-c) puts the step edges {:+.1} ms from where ΔP does (its rise differs from the model's line: the transducer's place, the tubing): the phase is ΔP's, the C line chose the step",
                    -d * 1e3
                ));
            }
            l
        } else {
            lag_signal
        };
        let per = fold.per_cycle();
        let mut lags = Vec::new();
        for j in 0..cycles {
            let f = fold.of(dp_raw, j * per, (j + 1) * per);
            if let Some(l) = best_lag(&f, model_q, Some((lag, bins / 12))) {
                // Unwrap around the global lag.
                let mut d = l - lag;
                if d > bins as f64 / 2.0 {
                    d -= bins as f64;
                }
                if d < -(bins as f64) / 2.0 {
                    d += bins as f64;
                }
                lags.push(d);
            }
        }
        let nl = lags.len() as f64;
        let spread = if nl > 1.0 {
            let m = lags.iter().sum::<f64>() / nl;
            (lags.iter().map(|d| (d - m).powi(2)).sum::<f64>() / (nl - 1.0)).sqrt()
        } else {
            f64::NAN
        };
        Ok(Phase {
            lag,
            lags: lags.len(),
            spread,
        })
    }
}

/// ΔP's zero: measured (a window or a no-flow capture), given, or estimated from the
/// pumping data as the intercept of ΔP against the nominal model's outlet flow
/// `model_q` shifted by `lag` (with a warning).
#[allow(
    clippy::too_many_arguments,
    reason = "the stages' inputs, each used once"
)]
fn find_zero(
    spec: &ImportSpec,
    chain: &SensorChainSettings,
    fold: &Fold,
    dp_raw: &[f64],
    model_q: &[f64],
    lag: f64,
    cycles_in: usize,
    warnings: &mut Vec<String>,
) -> Result<ZeroUsed, ImportError> {
    let (bins, n, per) = (fold.bins, dp_raw.len(), fold.per_cycle());
    Ok(match &spec.zero {
        ZeroSpec::Measured { a_v, b_v, from, .. } => ZeroUsed {
            source: from,
            delta_p_offset_pa: chain.sensor_a.pa_from_volts(*a_v)
                - chain.sensor_b.pa_from_volts(*b_v),
            delta_p_offset_stderr_pa: None,
        },
        ZeroSpec::OffsetPa(x) => ZeroUsed {
            source: "given",
            delta_p_offset_pa: *x,
            delta_p_offset_stderr_pa: None,
        },
        ZeroSpec::Estimate => {
            let q = &model_q;
            let shift = lag.round() as usize;
            // ΔP(φ) = α·Q(φ − lag) + offset over the folded bins: the offset is the intercept.
            let regress = |f: &[f64]| -> Option<f64> {
                let pts: Vec<(f64, f64)> = (0..bins)
                    .filter(|b| f[*b].is_finite())
                    .map(|b| (q[(b + bins - shift % bins) % bins], f[b]))
                    .collect();
                let k = pts.len() as f64;
                if k < 3.0 {
                    return None;
                }
                let (mx, my) = (
                    pts.iter().map(|p| p.0).sum::<f64>() / k,
                    pts.iter().map(|p| p.1).sum::<f64>() / k,
                );
                let sxx: f64 = pts.iter().map(|p| (p.0 - mx).powi(2)).sum();
                let sxy: f64 = pts.iter().map(|p| (p.0 - mx) * (p.1 - my)).sum();
                (sxx > 0.0).then(|| my - sxy / sxx * mx)
            };
            let fold_dp = |from: usize, to: usize| fold.of(dp_raw, from, to);
            let offset = regress(&fold_dp(0, n)).ok_or_else(|| {
                ImportError::TooShort("no cycle to estimate ΔP's zero from".into())
            })?;
            let per_cycle: Vec<f64> = (0..cycles_in)
                .filter_map(|j| regress(&fold_dp(j * per, (j + 1) * per)))
                .collect();
            let k = per_cycle.len() as f64;
            let se = (k > 1.0).then(|| {
                let m = per_cycle.iter().sum::<f64>() / k;
                (per_cycle.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (k - 1.0) / k).sqrt()
            });
            warnings.push(format!(
                "ΔP's zero is estimated from the pumping data with the nominal model ({offset:+.2} Pa, the intercept of ΔP against the model's outlet flow): a measured zero is better; give --zero-window-s START,END (a stretch of this capture with the pump stopped or the lines vented), --zero-capture FILE (a no-flow capture) or --zero-offset-pa X (a known offset)"
            ));
            ZeroUsed {
                source: "estimated",
                delta_p_offset_pa: offset,
                delta_p_offset_stderr_pa: se,
            }
        }
    })
}

/// The step edges from the warm-up edge at `t_warm` (the table one period later) to
/// `t_end`, at their run times, s (`t0`: the capture's first time).
fn step_edges(drive: &Drive, t0: f64, t_warm: f64, t_end: f64) -> Vec<(f64, CoreInput)> {
    let step_s = 1.0 / drive.freq_hz;
    let cycle_s = drive.sequence.len() as f64 / drive.freq_hz;
    let to_us = |tt: f64| ((tt - t0) * 1e6).round().max(0.0) as u64 + 1_000_000;
    let steps = drive.sequence.len();
    debug_assert!(step_s > 0.0);
    let mut edges: Vec<(f64, CoreInput)> = vec![(
        t_warm,
        CoreInput::Step {
            step_index: steps as u8,
            cycle_index: 0,
            t_unit_us: to_us(t_warm),
            lines: line_states(drive.sequence.warm_up_states()),
        },
    )];
    let mut kk = 0usize;
    loop {
        let te = t_warm + cycle_s + kk as f64 * step_s;
        if te > t_end {
            break;
        }
        edges.push((
            te,
            CoreInput::Step {
                step_index: (kk % steps) as u8,
                cycle_index: (kk / steps) as u32,
                t_unit_us: to_us(te),
                lines: line_states(drive.sequence.states(kk)),
            },
        ));
        kk += 1;
    }
    edges
}

/// The batches: one vented batch at the zero `zero_volts` before the run, then the
/// samples from `i_first` in whole batches of [`BATCH_SAMPLES`], each at its last sample's
/// run time, s.
fn sample_batches(
    av: &Averaged,
    chain: &SensorChainSettings,
    zero_volts: [f64; 3],
    t_warm: f64,
    i_first: usize,
) -> Result<Vec<(f64, CoreInput)>, ImportError> {
    let (va, vb, vc, n, period_us) = (&av.va, &av.vb, &av.vc, av.n, av.period_us);
    let (t0, dt) = (av.t0, av.dt);
    let t = |i: usize| t0 + i as f64 * dt;
    let to_us = |tt: f64| ((tt - t0) * 1e6).round().max(0.0) as u64 + 1_000_000;
    let channels = 2 + u8::from(vc.is_some());
    let adc = chain.adc;
    let mut batches: Vec<(f64, CoreInput)> = Vec::new();
    let mut seq = 0u32;
    {
        let max = f64::from(adc.max_count());
        let dither = |v: f64, k: usize| -> u16 {
            let f = (v / adc.vref_v * max).clamp(0.0, max);
            let lo = f.floor();
            let ups = ((f - lo) * BATCH_SAMPLES as f64).round() as usize;
            (lo as u16)
                .saturating_add(u16::from(k < ups))
                .min(adc.max_count())
        };
        let mut counts = Vec::with_capacity(BATCH_SAMPLES * usize::from(channels));
        for k in 0..BATCH_SAMPLES {
            counts.push(dither(zero_volts[0], k));
            counts.push(dither(zero_volts[1], k));
            if vc.is_some() {
                counts.push(dither(zero_volts[2], k));
            }
        }
        let counts = SampleCounts::from_slice(&counts)
            .map_err(|_| ImportError::TooShort("batch too large (a bug)".into()))?;
        let first_us =
            to_us(t_warm).saturating_sub(u64::from(period_us) * (BATCH_SAMPLES as u64 + 1));
        batches.push((
            t_warm - 1.0,
            CoreInput::Batch(Box::new(SampleBatch {
                t_first_us: UnitMicros(first_us),
                sample_period_us: period_us,
                sequence: seq,
                channel_count: channels,
                counts,
            })),
        ));
        seq += 1;
    }
    let mut i = i_first;
    while i + BATCH_SAMPLES <= n {
        let mut counts = Vec::with_capacity(BATCH_SAMPLES * usize::from(channels));
        for s in i..i + BATCH_SAMPLES {
            // Channels in ascending order: a (0), b (1), line C (3).
            counts.push(adc.counts_from_volts(va[s]));
            counts.push(adc.counts_from_volts(vb[s]));
            if let Some(c) = &vc {
                counts.push(adc.counts_from_volts(c[s]));
            }
        }
        let counts = SampleCounts::from_slice(&counts)
            .map_err(|_| ImportError::TooShort("batch too large (a bug)".into()))?;
        batches.push((
            t(i + BATCH_SAMPLES - 1),
            CoreInput::Batch(Box::new(SampleBatch {
                t_first_us: UnitMicros(to_us(t(i))),
                sample_period_us: period_us,
                sequence: seq,
                channel_count: channels,
                counts,
            })),
        ));
        seq = seq.wrapping_add(1);
        i += BATCH_SAMPLES;
    }
    if batches.len() < 2 {
        return Err(ImportError::TooShort(
            "no whole batch after the first cycle start".into(),
        ));
    }
    Ok(batches)
}

/// The Q_av mode and, from a balance log, its readings within the capture's pumping part
/// (`t_warm` to `t_end`), as (run time, kg).
fn balance_q_av(
    spec: &ImportSpec,
    t_warm: f64,
    t_end: f64,
    cycle_s: f64,
    warnings: &mut Vec<String>,
) -> Result<(QavMode, Vec<(f64, f64)>), ImportError> {
    let mut balance = Vec::new();
    let q_av = match &spec.q_av {
        QavSource::Given(q) => QavMode::Given { q_av_m3_s: *q },
        QavSource::Balance(readings) => {
            for (tb, kg) in readings {
                if *tb >= t_warm && *tb <= t_end {
                    balance.push((tb - t_warm, *kg));
                }
            }
            let (first, last) = (
                readings.first().map_or(f64::NAN, |r| r.0),
                readings.last().map_or(f64::NAN, |r| r.0),
            );
            let steady_s = t_warm + 3.0 * cycle_s;
            if balance.len() < 5 {
                return Err(ImportError::Invalid {
                    field: "--balance".into(),
                    value: format!(
                        "{} readings from {first:.3} s to {last:.3} s on the capture's axis",
                        readings.len()
                    ),
                    allowed: format!(
                        "at least 5 readings within the capture's pumping part ({t_warm:.3} s to {t_end:.3} s) are needed: check --balance-start-s and --balance-interval-s"
                    ),
                });
            }
            if first > steady_s || last < t_end - cycle_s.max(1.0) {
                warnings.push(format!(
                    "the balance log spans {first:.3} s to {last:.3} s on the capture's axis, the capture's pumping part {t_warm:.3} s to {t_end:.3} s: Q_av comes from the overlap only ({} readings); check --balance-start-s and --balance-interval-s",
                    balance.len()
                ));
            }
            QavMode::Balance {
                water_density_kg_m3: pumpbench_host_core::qav::WATER_DENSITY_20C_KG_M3,
                steady_from_s: 2.0 * cycle_s,
                min_readings: 5,
            }
        }
    };
    Ok((q_av, balance))
}

/// Writes `imp` as a recording at `path`: the core replayed over the inputs records every
/// topic (raw batches, steps, volts, ΔP, Q measured and model, line pressures), plus the
/// balance readings. `run_config` is stored beside the core configuration.
pub fn write_recording(
    path: &Path,
    imp: &Imported,
    mut run_config: BTreeMap<String, String>,
    overwrite: bool,
) -> Result<pumpbench_host_core::core::Summary, ImportError> {
    let core_json = serde_json::to_string(&imp.cfg).unwrap_or_default();
    run_config.insert("core_config".into(), core_json);
    // A capture has no wall-clock start: the one given in run_config, else now.
    let start = run_config
        .get("start_time_unix_ns")
        .and_then(|s| s.parse().ok())
        .unwrap_or_else(|| Nanos::now_unix().0);
    if path.exists() && !overwrite {
        return Err(RecordError::AlreadyExists {
            path: path.to_path_buf(),
        }
        .into());
    }
    // Written under a temporary name beside the target and renamed when complete.
    let temp = pumpbench_record::output::temp_beside(path, "tmp");
    let result = write_recording_to(&temp, imp, run_config, start);
    match result {
        Ok(summary) => {
            std::fs::rename(&temp, path).map_err(|source| RecordError::Open {
                path: path.to_path_buf(),
                source,
            })?;
            Ok(summary)
        }
        Err(e) => {
            let _ = std::fs::remove_file(&temp);
            Err(e)
        }
    }
}

fn write_recording_to(
    path: &Path,
    imp: &Imported,
    run_config: BTreeMap<String, String>,
    start: u64,
) -> Result<pumpbench_host_core::core::Summary, ImportError> {
    let rec = Recorder::create_with(
        path,
        &RunMetadata::default(),
        &RecorderOptions {
            overwrite: true,
            ..RecorderOptions::default()
        },
    )?;
    let mut core = HostCore::new(imp.cfg.clone())?;
    let mut bus = EventBus::new(start, Some(start));
    bus.subscribe(Box::new(RecorderSubscriber::new(
        rec.sender(),
        run_config,
        true,
    )));
    // The balance readings are inputs in time order: the core emits each as it takes it.
    feed(&mut core, &imp.inputs, &mut bus)?;
    bus.finish();
    drop(bus);
    rec.close()?;
    Ok(core.summary())
}

/// A balance log read for `import --balance`.
#[derive(Debug, Clone, PartialEq)]
pub struct BalanceLog {
    /// (time on the capture's axis, s; mass, kg), in time order.
    pub readings: Vec<(f64, f64)>,
    /// `ohaus` (print lines at a given interval), `ohaus_timed` (lines with a time of
    /// day) or `csv` (time, mass).
    pub format: &'static str,
}

/// `hh:mm:ss[.fff]` → s since midnight.
fn clock_s(s: &str) -> Option<f64> {
    let mut it = s.split(':');
    let (h, m, sec) = (it.next()?, it.next()?, it.next()?);
    if it.next().is_some() {
        return None;
    }
    let (h, m): (u32, u32) = (h.trim().parse().ok()?, m.trim().parse().ok()?);
    let sec: f64 = sec.trim().parse().ok()?;
    (h < 48 && m < 60 && (0.0..61.0).contains(&sec)).then(|| f64::from(h * 3600 + m * 60) + sec)
}

/// A time cell: seconds, or a time of day `hh:mm:ss[.fff]`.
fn time_cell(s: &str) -> Option<f64> {
    let s = s.trim();
    if s.contains(':') {
        // A date before the time (`2026-12-23 14:05:01.2`, `2026-12-23T14:05:01`): the time.
        let t = s.rsplit([' ', 'T']).next().unwrap_or(s);
        return clock_s(t);
    }
    s.parse::<f64>()
        .ok()
        .filter(|v| v.is_finite() && v.abs() <= 1e9)
}

/// Reads a balance log: OHAUS print lines (one reading a line; then `interval_s` is
/// needed, as a scale printing without times gives no clock), OHAUS lines after a time of
/// day (`14:05:01 20.0123 g`), or a CSV of time and mass (a header row optional: `t_s`,
/// `time` …, and `mass_g`, `mass_kg`, `mass_mg` or `mass`, in g when the unit is not
/// named). The first reading is put at `start_s` on the capture's axis; the log's own
/// times (or the interval) give the others. Lines that are not readings are skipped.
pub fn parse_balance_log(
    text: &str,
    start_s: f64,
    interval_s: Option<f64>,
) -> Result<BalanceLog, ImportError> {
    let text = text.strip_prefix('\u{feff}').unwrap_or(text);
    let mut timed: Vec<(f64, f64)> = Vec::new();
    let mut untimed: Vec<f64> = Vec::new();
    let mut csv: Vec<(f64, f64)> = Vec::new();
    let mut mass_per_unit_kg = 1e-3;
    for line in text.lines() {
        let l = line.trim();
        if l.is_empty() {
            continue;
        }
        let c: Vec<&str> = l
            .split([',', ';', '\t'])
            .map(|x| x.trim().trim_matches('"'))
            .collect();
        if c.len() >= 2 {
            if let (Some(t), Ok(m)) = (time_cell(c[0]), c[1].parse::<f64>()) {
                if m.is_finite() && m.abs() <= 1e9 {
                    csv.push((t, m));
                    continue;
                }
            }
            // A header row names the mass's unit.
            let h = c[1].to_ascii_lowercase();
            if csv.is_empty() && c[1].parse::<f64>().is_err() {
                if h.contains("kg") {
                    mass_per_unit_kg = 1.0;
                } else if h.contains("mg") {
                    mass_per_unit_kg = 1e-6;
                }
                continue;
            }
        }
        // A time of day, then an OHAUS line.
        if let Some((first, rest)) = l.split_once(char::is_whitespace) {
            if let Some(t) = first.contains(':').then(|| clock_s(first)).flatten() {
                if let Ok(pumpbench_bench::balance::ohaus::OhausLine::Reading(r)) =
                    pumpbench_bench::balance::ohaus::parse_line(rest.trim().as_bytes())
                {
                    timed.push((t, r.mass_kg()));
                    continue;
                }
            }
        }
        if let Ok(pumpbench_bench::balance::ohaus::OhausLine::Reading(r)) =
            pumpbench_bench::balance::ohaus::parse_line(l.as_bytes())
        {
            untimed.push(r.mass_kg());
        }
    }
    let finish = |mut v: Vec<(f64, f64)>, format| -> Result<BalanceLog, ImportError> {
        // By time, whatever the order of the lines; a day's midnight wrap kept in order.
        let t0 = v.first().map_or(0.0, |r| r.0);
        for r in &mut v {
            if format == "ohaus_timed" && r.0 < t0 - 43_200.0 {
                r.0 += 86_400.0;
            }
        }
        v.sort_by(|a, b| a.0.total_cmp(&b.0));
        let first = v.first().map_or(0.0, |r| r.0);
        Ok(BalanceLog {
            readings: v
                .into_iter()
                .map(|(t, kg)| (start_s + (t - first), kg))
                .collect(),
            format,
        })
    };
    if csv.len() >= untimed.len().max(timed.len()) && !csv.is_empty() {
        return finish(
            csv.into_iter()
                .map(|(t, m)| (t, m * mass_per_unit_kg))
                .collect(),
            "csv",
        );
    }
    if timed.len() >= untimed.len() && !timed.is_empty() {
        return finish(timed, "ohaus_timed");
    }
    let Some(dt) = interval_s else {
        return Err(ImportError::Invalid {
            field: "--balance-interval-s".into(),
            value: "not given".into(),
            allowed: format!(
                "the log's {} OHAUS lines carry no times: give the balance's print interval in s (e.g. 1 for one line a second), or a log with times (a CSV of t_s,mass_g)",
                untimed.len()
            ),
        });
    };
    Ok(BalanceLog {
        readings: untimed
            .into_iter()
            .enumerate()
            .map(|(i, kg)| (start_s + i as f64 * dt, kg))
            .collect(),
        format: "ohaus",
    })
}

/// Parses balance lines (OHAUS print format, one reading a line), `interval_s` apart from
/// `t_start_s` on the capture's axis; lines that are not readings are skipped.
pub fn parse_balance_lines(text: &str, t_start_s: f64, interval_s: f64) -> Vec<(f64, f64)> {
    parse_balance_log(text, t_start_s, Some(interval_s))
        .map(|l| l.readings)
        .unwrap_or_default()
}

/// A capture in the Tektronix MSO/DPO CSV layout: the header block, a `TIME,…` row and the
/// samples (for tests and examples: captures written from the model with a known truth).
pub fn tektronix_csv(model: &str, t_s: &[f64], columns: &[(&str, &[f64])]) -> String {
    use std::fmt::Write;
    let dt = if t_s.len() > 1 { t_s[1] - t_s[0] } else { 0.0 };
    let mut s = String::new();
    for (k, v) in [
        ("Model", model.to_string()),
        ("Firmware Version", "2.40".to_string()),
        ("", String::new()),
        ("Point Format", "Y".to_string()),
        ("", String::new()),
        ("Horizontal Units", "S".to_string()),
        ("Sample Interval", format!("{dt:e}")),
        ("Record Length", format!("{:e}", t_s.len() as f64)),
        ("Gating", "0.0% to 100.0%".to_string()),
        ("", String::new()),
        ("Probe Attenuation", "1".to_string()),
        ("Vertical Units", "V".to_string()),
        ("Vertical Offset", "0".to_string()),
        ("Vertical Scale", "5.0e-01".to_string()),
        ("Label", String::new()),
    ] {
        let _ = writeln!(s, "{k},{v}");
    }
    s.push_str("TIME");
    for (n, _) in columns {
        s.push(',');
        s.push_str(n);
    }
    s.push('\n');
    for (i, t) in t_s.iter().enumerate() {
        let _ = write!(s, "{t:.6e}");
        for (_, v) in columns {
            let _ = write!(s, ",{:.5}", v.get(i).copied().unwrap_or(f64::NAN));
        }
        s.push('\n');
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tektronix_and_plain_headers_are_read() {
        let tek = "Model,MSO3024\nFirmware Version,2.40\n\nPoint Format,Y\nHorizontal Units,S\nSample Interval,1e-04\nRecord Length,3\nProbe Attenuation,1\nVertical Units,V\nVertical Scale,0.5\nTIME,CH1,CH2\n-1.0e-04,0.51,0.52\n0.0,0.53,9.9E37\n1.0e-04,0.55,0.56\n";
        let c = parse_capture(tek).unwrap();
        assert_eq!(c.header_value("model"), Some("MSO3024"));
        assert_eq!(c.header_value("Sample Interval"), Some("1e-04"));
        assert_eq!(c.columns, ["CH1", "CH2"]);
        assert_eq!(c.t_s.len(), 3);
        assert_eq!(c.column("ch2").unwrap()[0], 0.52);
        let plain = "t_s,a_v,b_v\n0,1,2\n0.001,1,2\n";
        let p = parse_capture(plain).unwrap();
        assert!(p.header.is_empty());
        assert_eq!(p.columns, ["a_v", "b_v"]);
        let e = parse_capture("TIME,CH1\n0,1\n0,2\n")
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("line 3") && e.contains("does not increase"),
            "{e}"
        );
        assert!(parse_capture("1,2\n").is_err());
        // Rows in any order are read by time; a time twice is refused by its lines.
        let sorted = parse_capture("t_s,a_v,b_v\n0,1,5\n1,2,6\n2,3,7\n3,4,8\n").unwrap();
        let shuffled = parse_capture("t_s,a_v,b_v\n2,3,7\n0,1,5\n3,4,8\n1,2,6\n").unwrap();
        assert_eq!(shuffled.t_s, sorted.t_s);
        assert_eq!(shuffled.values, sorted.values);
        let e = parse_capture("t_s,a_v\n2,3\n0,1\n2,4\n")
            .unwrap_err()
            .to_string();
        assert!(e.contains("line 4") && e.contains("line 2"), "{e}");
        assert!(parse_capture("TIME,CH1\n0,x\n1,2\n")
            .unwrap()
            .column("CH1")
            .unwrap()[0]
            .is_nan());
    }

    use proptest::prelude::*;

    fn check_capture(cap: &Capture) {
        assert!(cap.columns.len() <= MAX_COLUMNS);
        assert_eq!(cap.columns.len(), cap.values.len());
        for v in &cap.values {
            assert_eq!(v.len(), cap.t_s.len());
        }
        assert!(cap.t_s.windows(2).all(|w| w[0] < w[1]));
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(200))]

        /// Any bytes: no panic, and what parses is well-formed.
        #[test]
        fn any_bytes_never_panic(data in proptest::collection::vec(any::<u8>(), 0..2000)) {
            let text = decode_text(&data);
            if let Ok(cap) = parse_capture(&text) {
                check_capture(&cap);
            }
            for i in [None, Some(0.5)] {
                if let Ok(log) = parse_balance_log(&text, 1.0, i) {
                    prop_assert!(log.readings.windows(2).all(|w| w[0].0 <= w[1].0));
                    prop_assert!(log.readings.iter().all(|r| r.0.is_finite() && r.1.is_finite()));
                }
            }
        }

        /// CSV-like text (digits, commas, signs, names, line ends of any kind).
        #[test]
        fn csv_like_text_never_panics(text in "(TIME|t_s|CH[0-9]|Source|Record Length|[-+0-9.eE]{0,8}|,|;|\\t| |\r|\n|\r\n|NaN|inf|g|kg|[0-9]{1,2}:[0-9]{2}:[0-9]{2}){0,300}") {
            if let Ok(cap) = parse_capture(&decode_text(text.as_bytes())) {
                check_capture(&cap);
            }
            let _ = parse_balance_log(&text, 0.0, Some(1.0));
        }

        /// The three layouts written with any line ends (and a BOM) read back the values.
        #[test]
        fn layouts_round_trip(
            n in 3usize..60,
            dt in 1e-5f64..1e-2,
            t0 in -10.0f64..10.0,
            crlf in 0u8..3,
            bom in any::<bool>(),
            seed in any::<u64>(),
        ) {
            use rand::{Rng, SeedableRng};
            let mut rng = rand_pcg::Pcg64::seed_from_u64(seed);
            let t: Vec<f64> = (0..n).map(|i| t0 + i as f64 * dt).collect();
            let a: Vec<f64> = (0..n).map(|_| rng.gen_range(0.0..5.0)).collect();
            let b: Vec<f64> = (0..n).map(|_| rng.gen_range(0.0..5.0)).collect();
            let end = |s: String| -> Vec<u8> {
                let s = match crlf {
                    0 => s,
                    1 => s.replace('\n', "\r\n"),
                    _ => s.replace('\n', "\r"),
                };
                let mut v = if bom { vec![0xEF, 0xBB, 0xBF] } else { Vec::new() };
                v.extend_from_slice(s.as_bytes());
                v
            };
            let tek = tektronix_csv("MSO3024", &t, &[("CH1", &a), ("CH2", &b)]);
            let cap = parse_capture(&decode_text(&end(tek))).unwrap();
            prop_assert_eq!(cap.t_s.len(), n);
            prop_assert!((cap.column("CH2").unwrap()[n - 1] - b[n - 1]).abs() < 1e-5);
            let mut plain = String::from("t_s,a_v,b_v\n");
            let mut tds = String::new();
            for i in 0..n {
                plain += &format!("{},{},{}\n", t[i], a[i], b[i]);
                let (k, v) = if i == 0 { ("Source", "CH1") } else { ("", "") };
                tds += &format!("{k},{v},,{},{},\n", t[i], a[i]);
            }
            let cap = parse_capture(&decode_text(&end(plain))).unwrap();
            prop_assert_eq!(&cap.columns, &vec!["a_v".to_string(), "b_v".to_string()]);
            prop_assert_eq!(cap.column("b_v").unwrap(), &b[..]);
            let cap = parse_capture(&decode_text(&end(tds))).unwrap();
            prop_assert_eq!(&cap.columns, &vec!["CH1".to_string()]);
            prop_assert_eq!(cap.column("CH1").unwrap(), &a[..]);
            prop_assert_eq!(&cap.t_s, &t);
        }

        /// A balance log as CSV in any line order is read by time; OHAUS lines without times
        /// need the interval.
        #[test]
        fn balance_logs_are_read_by_time(n in 5usize..40, seed in any::<u64>()) {
            use rand::seq::SliceRandom;
            use rand::SeedableRng;
            let mut rng = rand_pcg::Pcg64::seed_from_u64(seed);
            let mut rows: Vec<(f64, f64)> = (0..n).map(|i| (i as f64, 20.0 + 0.001 * i as f64)).collect();
            rows.shuffle(&mut rng);
            let mut csv = String::from("t_s,mass_g\n");
            let mut ohaus = String::new();
            for (t, m) in &rows {
                csv += &format!("{t},{m}\n");
                ohaus += &format!("{m:>11.4} g\n");
            }
            let log = parse_balance_log(&csv, 5.0, None).unwrap();
            prop_assert_eq!(log.format, "csv");
            prop_assert_eq!(log.readings.len(), n);
            for (i, r) in log.readings.iter().enumerate() {
                prop_assert!((r.0 - (5.0 + i as f64)).abs() < 1e-9);
                prop_assert!((r.1 - (20.0 + 0.001 * i as f64) * 1e-3).abs() < 1e-12);
            }
            let e = parse_balance_log(&ohaus, 0.0, None).unwrap_err().to_string();
            prop_assert!(e.contains("--balance-interval-s"), "{}", e);
            let log = parse_balance_log(&ohaus, 0.0, Some(1.0)).unwrap();
            prop_assert_eq!(log.format, "ohaus");
            prop_assert_eq!(log.readings.len(), n);
        }
    }

    #[test]
    fn timed_ohaus_lines_and_text_encodings_are_read() {
        let log = "14:05:01   20.0010 g\n14:05:02   20.0020 g\n14:05:03   20.0030 g\n";
        let l = parse_balance_log(log, 2.0, None).unwrap();
        assert_eq!(l.format, "ohaus_timed");
        assert_eq!(l.readings.len(), 3);
        assert!((l.readings[2].0 - 4.0).abs() < 1e-9);
        let mut utf16 = vec![0xFF, 0xFE];
        for u in "t_s,a\r\n0,1\r\n1,2\r\n".encode_utf16() {
            utf16.extend_from_slice(&u.to_le_bytes());
        }
        let cap = parse_capture(&decode_text(&utf16)).unwrap();
        assert_eq!(cap.column("a").unwrap(), &[1.0, 2.0]);
        // Latin-1 (a scope's µ in a header) is read, not refused.
        let latin = b"Model,TDS\xb5\nTIME,CH1\n0,1\n1,2\n";
        assert_eq!(parse_capture(&decode_text(latin)).unwrap().t_s.len(), 2);
    }

    #[test]
    fn the_phase_search_is_linear_in_the_bins() {
        // 200 000 bins (a slow step rate at 1 kHz): the coarse-to-fine search finds the lag
        // of a shifted pulse; a direct search would take 4·10¹⁰ products.
        let n = 200_000;
        let m: Vec<f64> = (0..n)
            .map(|b| (-((b as f64 - 50_000.0) / 3000.0).powi(2)).exp())
            .collect();
        let f: Vec<f64> = (0..n)
            .map(|b| (-((b as f64 - 50_000.0 - 71_234.4) / 3000.0).powi(2)).exp())
            .collect();
        let l = best_lag(&f, &m, None).unwrap();
        assert!((l - 71_234.4).abs() < 0.5, "{l}");
        let l = best_lag(&f, &m, Some((71_000.0, 2000))).unwrap();
        assert!((l - 71_234.4).abs() < 0.5, "{l}");
    }

    #[test]
    fn the_lag_of_a_shifted_pulse_is_found_to_a_fraction_of_a_bin() {
        let n = 200;
        let m: Vec<f64> = (0..n)
            .map(|b| (-((b as f64 - 50.0) / 6.0).powi(2)).exp())
            .collect();
        let f: Vec<f64> = (0..n)
            .map(|b| (-((b as f64 - 50.0 - 37.3) / 6.0).powi(2)).exp())
            .collect();
        let l = best_lag(&f, &m, None).unwrap();
        assert!((l - 37.3).abs() < 0.2, "{l}");
        let l = best_lag(&f, &m, Some((36.0, 5))).unwrap();
        assert!((l - 37.3).abs() < 0.2, "{l}");
    }
}
