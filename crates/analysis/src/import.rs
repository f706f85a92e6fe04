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
use pumpbench_bench::sensor::CH_LINES;
use pumpbench_bench::sensor::CH_SENSOR_A;
use pumpbench_bench::sensor::CH_SENSOR_B;
use pumpbench_host_core::core::CoreConfig;
use pumpbench_host_core::core::CoreError;
use pumpbench_host_core::core::HostCore;
use pumpbench_host_core::core::QavMode;
use pumpbench_host_core::events::At;
use pumpbench_host_core::events::EventBus;
use pumpbench_host_core::events::EventSink;
use pumpbench_host_core::events::RunEvent;
use pumpbench_host_core::signal::chain::SensorChainSettings;
use pumpbench_host_core::table::line_states;
use pumpbench_host_core::topics::BalanceReading;
use pumpbench_host_core::Nanos;
use pumpbench_model::pump::Drive;
use pumpbench_model::pump::ModelOptions;
use pumpbench_model::pump::ParamError;
use pumpbench_model::pump::Pump;
use pumpbench_model::sequence::Sequence;
use pumpbench_model::sim::simulate;
use pumpbench_model::sim::SimSettings;
use pumpbench_record::inputs::feed;
use pumpbench_record::inputs::CoreInput;
use pumpbench_record::recording::RecorderSubscriber;
use pumpbench_record::RecordError;
use pumpbench_record::Recorder;
use pumpbench_record::RecorderOptions;
use pumpbench_record::RunMetadata;
use std::collections::BTreeMap;
use std::path::Path;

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
    line.split(',')
        .map(|c| c.trim().trim_matches('"'))
        .collect()
}

/// Parses a Tektronix CSV (a `Key,Value` header block, then a `TIME,CH1,…` row and the
/// samples) or a plain CSV whose first row names the columns, time first (`TIME`, `t_s`,
/// `time_s` or `t`, in s).
pub fn parse_capture(text: &str) -> Result<Capture, ImportError> {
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
    if names.len() < 2 {
        return Err(ImportError::Format {
            line: row + 1,
            message: "no channel column after the time column".into(),
        });
    }
    cap.columns = names[1..].to_vec();
    cap.values = vec![Vec::new(); cap.columns.len()];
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
            return Err(ImportError::Format {
                line: i + 1,
                message: format!("time {t} s does not increase"),
            });
        }
        cap.t_s.push(t);
        for (k, v) in cap.values.iter_mut().enumerate() {
            // Scopes write clipped samples as out-of-range markers; keep them as NaN.
            v.push(c[k + 1].parse::<f64>().unwrap_or(f64::NAN));
        }
    }
    if cap.t_s.len() < 2 {
        return Err(ImportError::TooShort(format!("{} samples", cap.t_s.len())));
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
    /// What the phase was found from: "line_c" or "delta_p".
    pub phase_from: &'static str,
    /// Sample period after averaging, s.
    pub sample_period_s: f64,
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

/// The lag (bins) maximising Σ_b f(b)·m(b − lag), refined by a parabola; `window`: only lags
/// within ± of `around`.
fn best_lag(f: &[f64], m: &[f64], around: Option<(f64, usize)>) -> Option<f64> {
    let n = m.len();
    if n < 3 || f.len() != n {
        return None;
    }
    let mf = f.iter().filter(|v| v.is_finite()).sum::<f64>() / n as f64;
    let mm = m.iter().sum::<f64>() / n as f64;
    let c = |lag: usize| -> f64 {
        (0..n)
            .filter(|b| f[*b].is_finite())
            .map(|b| (f[b] - mf) * (m[(b + n - lag) % n] - mm))
            .sum()
    };
    let lags: Vec<usize> = match around {
        None => (0..n).collect(),
        Some((centre, w)) => {
            let c0 = centre.round() as i64;
            (-(w as i64)..=w as i64)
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

/// Builds the core's inputs for `cap` as `spec` describes it.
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
    let dt_scope = (cap.t_s[cap.t_s.len() - 1] - cap.t_s[0]) / (cap.t_s.len() - 1) as f64;
    if !(dt_scope > 0.0 && dt_scope.is_finite()) {
        return Err(ImportError::TooShort("no time span".into()));
    }
    // Average k scope samples per imported sample: the period a whole number of µs ≤ 1 ms.
    let k = ((MAX_IMPORT_PERIOD_S / dt_scope).floor() as usize).max(1);
    let period_us = (k as f64 * dt_scope * 1e6).round().max(1.0) as u32;
    let dt = f64::from(period_us) * 1e-6;
    let chain = SensorChainSettings::default();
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
    let t0 = cap.t_s[0];
    let va: Vec<f64> = (0..n).map(|i| mean(a, i)).collect();
    let vb: Vec<f64> = (0..n).map(|i| mean(b, i)).collect();
    let vc: Option<Vec<f64>> = c.map(|c| (0..n).map(|i| mean(c, i)).collect());
    let t = |i: usize| t0 + i as f64 * dt;
    // The phase.
    let cycle_s = drive.sequence.len() as f64 / drive.freq_hz;
    let bins = (cycle_s / dt).round() as usize;
    let cycles_in = (n as f64 * dt / cycle_s).floor() as usize;
    if cycles_in < 3 {
        return Err(ImportError::TooShort(format!(
            "{:.3} s holds {cycles_in} cycles of {cycle_s:.3} s; at least 3 are needed",
            n as f64 * dt
        )));
    }
    let signal: Vec<f64> = match &vc {
        Some(c) => c.iter().map(|v| chain.lines[1].pa_from_volts(*v)).collect(),
        None => va
            .iter()
            .zip(&vb)
            .map(|(x, y)| chain.sensor_a.pa_from_volts(*x) - chain.sensor_b.pa_from_volts(*y))
            .collect(),
    };
    let model = model_cycle(&spec.pump, &drive, cycle_s / bins as f64, vc.is_some())?;
    let fold = |from: usize, to: usize| {
        let mut s = vec![0.0; bins];
        let mut m = vec![0u32; bins];
        for (i, v) in signal.iter().enumerate().take(to).skip(from) {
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
    };
    let all = fold(0, n);
    let lag = best_lag(&all, &model, None)
        .ok_or_else(|| ImportError::TooShort("no cycle to correlate".into()))?;
    let per = (cycle_s / dt).round() as usize;
    let mut lags = Vec::new();
    for j in 0..cycles_in {
        let f = fold(j * per, (j + 1) * per);
        if let Some(l) = best_lag(&f, &model, Some((lag, bins / 12))) {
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
    // Step 1's edge: model phase 0 sits at capture bin `lag`.
    let phase_rel = lag / bins as f64 * cycle_s;
    let phase_s = t0 + phase_rel;
    // The run: the warm-up edge at the first table start, the table one period later;
    // samples before the warm-up edge are not fed (the core would take them for a zero
    // reading with the lines vented).
    let t_warm = phase_s;
    let i_first = ((t_warm - t0) / dt).ceil().max(0.0) as usize;
    let to_us = |tt: f64| ((tt - t0) * 1e6).round().max(0.0) as u64 + 1_000_000;
    let steps = drive.sequence.len();
    let step_s = 1.0 / drive.freq_hz;
    let mut edges: Vec<(f64, CoreInput)> = vec![(
        t_warm,
        CoreInput::Step {
            step_index: steps as u8,
            cycle_index: 0,
            t_unit_us: to_us(t_warm),
            lines: line_states(drive.sequence.warm_up_states()),
        },
    )];
    let t_end = t(n - 1);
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
    let mask =
        (1u8 << CH_SENSOR_A) | (1u8 << CH_SENSOR_B) | vc.as_ref().map_or(0, |_| 1u8 << CH_LINES[1]);
    let channels = mask.count_ones() as u8;
    let adc = chain.adc;
    let mut batches: Vec<(f64, CoreInput)> = Vec::new();
    let mut seq = 0u32;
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
    if batches.is_empty() {
        return Err(ImportError::TooShort(
            "no whole batch after the first cycle start".into(),
        ));
    }
    let mut balance = Vec::new();
    let q_av = match &spec.q_av {
        QavSource::Given(q) => QavMode::Given { q_av_m3_s: *q },
        QavSource::Balance(readings) => {
            for (tb, kg) in readings {
                if *tb >= t_warm {
                    balance.push((tb - t_warm, *kg));
                }
            }
            QavMode::Balance {
                water_density_kg_m3: pumpbench_host_core::qav::WATER_DENSITY_20C_KG_M3,
                steady_from_s: 2.0 * cycle_s,
                min_readings: 5,
            }
        }
    };
    let mut all_inputs: Vec<(f64, u8, CoreInput)> = edges
        .into_iter()
        .map(|(tt, x)| (tt, 0, x))
        .chain(batches.into_iter().map(|(tt, x)| (tt, 1, x)))
        .chain(
            balance
                .iter()
                .map(|(tb, kg)| (tb + t_warm, 2, CoreInput::Balance(*tb, *kg))),
        )
        .collect();
    all_inputs.sort_by(|x, y| x.0.total_cmp(&y.0).then(x.1.cmp(&y.1)));
    let mut calib =
        pumpbench_host_core::signal::calib::CalibratorSettings::from_sequence(steps, step_s);
    calib.first_steady_cycle = 1;
    calib.max_sample_gap_s = 50.0 * dt;
    calib.mean_factor = 1.0;
    let cfg = CoreConfig {
        pump: spec.pump.clone(),
        options: ModelOptions::default(),
        drive,
        chain,
        channel_mask: mask,
        calibrator: calib,
        decimate: ((0.01 / dt).round() as u32).max(1),
        q_av,
        model_step_s: dt.min(1e-3),
    };
    Ok(Imported {
        cfg,
        inputs: all_inputs.into_iter().map(|(_, _, x)| x).collect(),
        balance,
        phase_s: phase_s + if phase_s < t0 { cycle_s } else { 0.0 },
        phase_stderr_s: spread / nl.sqrt() * dt,
        phase_cycles: lags.len(),
        phase_from: if vc.is_some() { "line_c" } else { "delta_p" },
        sample_period_s: dt,
    })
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
    feed(&mut core, &imp.inputs, &mut bus)?;
    for (t_s, kg) in &imp.balance {
        bus.emit(
            At::Run(*t_s),
            RunEvent::Balance(BalanceReading {
                t_s: *t_s,
                mass_g: kg * 1e3,
                stable: true,
                raw_line: format!("{:.4} g", kg * 1e3),
            }),
        );
    }
    bus.finish();
    drop(bus);
    rec.close()?;
    Ok(core.summary())
}

/// Parses balance lines (OHAUS print format, one reading a line), `interval_s` apart from
/// `t_start_s` on the capture's axis; lines that are not readings are skipped.
pub fn parse_balance_lines(text: &str, t_start_s: f64, interval_s: f64) -> Vec<(f64, f64)> {
    let mut out = Vec::new();
    for line in text.lines() {
        if let Ok(pumpbench_bench::balance::ohaus::OhausLine::Reading(r)) =
            pumpbench_bench::balance::ohaus::parse_line(line.as_bytes())
        {
            out.push((t_start_s + out.len() as f64 * interval_s, r.mass_kg()));
        }
    }
    out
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
        assert!(parse_capture("TIME,CH1\n0,x\n1,2\n")
            .unwrap()
            .column("CH1")
            .unwrap()[0]
            .is_nan());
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
