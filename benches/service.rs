//! Service benchmarks (issue 4 item 10), one custom-harness binary in four parts:
//!
//! - `acquisition`: the real `pumpbench run` at 10 kHz × 5 channels for 60 s against the
//!   simulated unit in memory (`run --sim`) and over a pseudo-terminal (`sim-unit --pty` +
//!   `run --serial`): samples, dropped, CRC errors from the `--json` summary, wall time,
//!   CPU per core (user + system CPU seconds of each process ÷ its wall seconds), peak RSS.
//! - `link`: the serial link's software ceiling over a pty (the bench writes 5-channel
//!   batches as fast as the pty takes them; the host side decodes them in order).
//! - `recorder`: the pumpbench `Recorder` against the bare `mcap` writer writing the same
//!   raw batches with the same schema and zstd chunking, alternating, medians.
//! - `edges`: step-edge timing through the real unit task (`run_unit`, the sans-IO
//!   `SimUnit`) and a host doing what `pumpbench run` does (the real link code, `HostCore`
//!   and `Recorder`; the sequencing is a copy of the session's, so that this bench does not
//!   depend on the session's API): the edge's unit time against the schedule, the
//!   wall-clock time the unit emitted it against the scheduled wall time, and its arrival
//!   at the host's link receiver; in memory and over a pty, at 10 kHz and 1 kHz sampling.
//!
//! ```text
//! cargo bench --bench service                       # everything, full figures (≈ 5 min)
//! cargo bench --bench service -- acquisition edges  # parts whose name contains a filter
//! cargo bench --bench service -- --quick            # short smoke run
//! ```
//!
//! A pty ignores the baud rate: the pty runs use 2,000,000 baud, which `run`'s capacity
//! check accepts for 10 kHz × 5 channels (921,600 does not). The box is shared and noisy:
//! compare ratios measured in the same run rather than absolute times.
#![allow(clippy::disallowed_methods)] // waits on and measures the wall clock; unbounded test pipes

use std::{
    collections::BTreeMap,
    fs::File,
    io::{BufRead, BufReader, BufWriter},
    path::{Path, PathBuf},
    process::{Child, Command, Stdio},
    sync::{
        atomic::{AtomicBool, Ordering},
        Arc, Mutex,
    },
    time::Duration,
};

use firmware_protocol::{
    ChannelMask, FrameBuf, HostMsg, LineStates, SampleBatch, SampleCounts, UnitConfig, UnitMicros,
    UnitMsg,
};
use pumpbench_host_core::{
    core::{CoreConfig, HostCore, QavMode},
    events::EventBus,
    sequencer::{ReconnectPolicy, SequencerConfig, SessionEnd},
    table::{line_states, unit_table},
    Nanos,
};
use pumpbench_model::{
    constants::M3_PER_UL,
    pump::{Drive, Preset, Pump},
    sequence::Sequence,
};
use pumpbench_record::{
    recording::RecorderSubscriber, RawBatch, RecordSender, Recorder, RecorderOptions, Recording,
    RunMetadata, Topic, TopicMessage,
};
use pumpbench_runtime::{
    link::{
        memory::memory_link,
        serial::{open_serial, SerialSpec},
        split_stream, LinkError, LinkStats, MsgRx, MsgTx,
    },
    plan::RunOptions,
    session::{run_session, OnceLink, SessionConfig},
    unit_task::{faulty_unit_tx, run_unit_with_clock},
};
use pumpbench_unit::{SimUnit, UnitSettings};
use tokio::time::Instant;
use tokio_serial::{SerialPort, SerialStream};
use tokio_util::sync::CancellationToken;

/// Channels sampled everywhere (the two Honeywell sensors and the three lines).
const CHANNELS: u8 = 5;
/// Baud rate given for the pty runs (ignored by a pty; accepted by the capacity check).
const PTY_BAUD: u32 = 2_000_000;
/// Samples per batch, as `pumpbench run` configures the unit.
const SAMPLES_PER_BATCH: u16 = 40;

// ----- small helpers ---------------------------------------------------------------------

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// Nearest-rank percentile of sorted values.
fn percentile(sorted: &[f64], p: f64) -> f64 {
    let rank = ((p / 100.0) * sorted.len() as f64).ceil() as usize;
    sorted[rank.clamp(1, sorted.len()) - 1]
}

/// `a − b` in µs, negative when `a` is earlier.
fn signed_us(a: Instant, b: Instant) -> f64 {
    match a.checked_duration_since(b) {
        Some(d) => d.as_secs_f64() * 1e6,
        None => -(b.duration_since(a).as_secs_f64() * 1e6),
    }
}

fn scratch_dir() -> PathBuf {
    let dir = std::env::temp_dir().join(format!("pumpbench-bench-service-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("scratch directory");
    dir
}

fn fresh(dir: &Path, name: &str) -> PathBuf {
    let p = dir.join(name);
    let _ = std::fs::remove_file(&p);
    p
}

fn runtime() -> tokio::runtime::Runtime {
    // As `pumpbench run`: two workers.
    tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .expect("tokio runtime")
}

// ----- 1. acquisition through the real binaries -------------------------------------------

/// Ticks per second of the CPU times in /proc (USER_HZ).
fn clock_ticks_per_s() -> f64 {
    let ticks = Command::new("getconf")
        .arg("CLK_TCK")
        .output()
        .ok()
        .and_then(|o| String::from_utf8(o.stdout).ok())
        .and_then(|s| s.trim().parse::<f64>().ok());
    ticks.filter(|t| *t > 0.0).unwrap_or(100.0)
}

/// User + system CPU ticks of this process's children reaped so far (`cutime` + `cstime`
/// of /proc/self/stat). Reaping one child at a time gives each child's own CPU time.
fn reaped_children_cpu_ticks() -> u64 {
    let stat = std::fs::read_to_string("/proc/self/stat").unwrap_or_default();
    let after_comm = stat.rsplit_once(')').map_or("", |(_, rest)| rest);
    let fields: Vec<&str> = after_comm.split_whitespace().collect();
    // Field numbers as in proc(5): the list starts at field 3 (state).
    let field = |n: usize| fields.get(n - 3).and_then(|x| x.parse::<u64>().ok());
    field(16).unwrap_or(0) + field(17).unwrap_or(0)
}

/// User + system CPU ticks of this process so far, all threads (`utime` + `stime`).
fn own_cpu_ticks() -> u64 {
    let stat = std::fs::read_to_string("/proc/self/stat").unwrap_or_default();
    let after_comm = stat.rsplit_once(')').map_or("", |(_, rest)| rest);
    let fields: Vec<&str> = after_comm.split_whitespace().collect();
    let field = |n: usize| fields.get(n - 3).and_then(|x| x.parse::<u64>().ok());
    field(14).unwrap_or(0) + field(15).unwrap_or(0)
}

/// Polls a process's peak resident set (VmHWM) until stopped; returns the largest seen, KiB.
struct RssWatch {
    stop: Arc<AtomicBool>,
    handle: std::thread::JoinHandle<u64>,
}

impl RssWatch {
    fn start(pid: u32) -> Self {
        let stop = Arc::new(AtomicBool::new(false));
        let flag = stop.clone();
        let handle = std::thread::spawn(move || {
            let path = format!("/proc/{pid}/status");
            let mut peak = 0u64;
            while !flag.load(Ordering::Relaxed) {
                let kib = std::fs::read_to_string(&path).ok().and_then(|s| {
                    s.lines()
                        .find_map(|l| l.strip_prefix("VmHWM:"))
                        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse::<u64>().ok())
                });
                peak = peak.max(kib.unwrap_or(0));
                std::thread::sleep(Duration::from_millis(100));
            }
            peak
        });
        RssWatch { stop, handle }
    }

    fn finish(self) -> u64 {
        self.stop.store(true, Ordering::Relaxed);
        self.handle.join().unwrap_or(0)
    }
}

/// Wall time, CPU time and peak RSS of one process.
#[derive(Debug, Clone, Copy)]
struct ProcStats {
    wall_s: f64,
    cpu_s: f64,
    peak_rss_kib: u64,
}

impl ProcStats {
    fn cpu_percent_of_one_core(&self) -> f64 {
        100.0 * self.cpu_s / self.wall_s
    }
}

fn pumpbench() -> Command {
    Command::new(env!("CARGO_BIN_EXE_pumpbench"))
}

/// Runs `pumpbench run ARGS` to the end: its `--json` summary and its process figures.
fn run_host(args: &[String], ticks_per_s: f64) -> Result<(serde_json::Value, ProcStats), String> {
    let start = std::time::Instant::now();
    let cpu0 = reaped_children_cpu_ticks();
    let child = pumpbench()
        .args(args)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .map_err(|e| format!("starting pumpbench run: {e}"))?;
    let rss = RssWatch::start(child.id());
    let out = child
        .wait_with_output()
        .map_err(|e| format!("waiting for pumpbench run: {e}"))?;
    let stats = ProcStats {
        wall_s: start.elapsed().as_secs_f64(),
        cpu_s: (reaped_children_cpu_ticks() - cpu0) as f64 / ticks_per_s,
        peak_rss_kib: rss.finish(),
    };
    // 0 = completed, 3 = completed with dropped data (reported below, not an error here).
    if !matches!(out.status.code(), Some(0 | 3)) {
        return Err(format!(
            "pumpbench run exited with {:?}: {}",
            out.status.code(),
            String::from_utf8_lossy(&out.stderr).trim()
        ));
    }
    let summary = serde_json::from_slice(&out.stdout)
        .map_err(|e| format!("parsing the --json summary: {e}"))?;
    Ok((summary, stats))
}

/// `pumpbench sim-unit --pty`, serving until killed.
struct PtyUnit {
    child: Child,
    path: String,
    start: std::time::Instant,
    rss: RssWatch,
    _stdout: BufReader<std::process::ChildStdout>,
}

impl PtyUnit {
    fn start() -> Result<Self, String> {
        let start = std::time::Instant::now();
        let mut child = pumpbench()
            .args(["sim-unit", "--pty"])
            .stdout(Stdio::piped())
            .stderr(Stdio::null())
            .spawn()
            .map_err(|e| format!("starting pumpbench sim-unit: {e}"))?;
        let stdout = child.stdout.take().ok_or("sim-unit has no stdout")?;
        let mut reader = BufReader::new(stdout);
        let mut line = String::new();
        reader
            .read_line(&mut line)
            .map_err(|e| format!("reading the pty path: {e}"))?;
        let path = line.trim().to_string();
        if !path.starts_with("/dev/") {
            let _ = child.kill();
            let _ = child.wait();
            return Err(format!("sim-unit printed {line:?}, not a device path"));
        }
        let rss = RssWatch::start(child.id());
        Ok(PtyUnit {
            child,
            path,
            start,
            rss,
            _stdout: reader,
        })
    }

    /// Kills and reaps it (no other child may be reaped meanwhile).
    fn stop(mut self, ticks_per_s: f64) -> ProcStats {
        let cpu0 = reaped_children_cpu_ticks();
        let _ = self.child.kill();
        let _ = self.child.wait();
        ProcStats {
            wall_s: self.start.elapsed().as_secs_f64(),
            cpu_s: (reaped_children_cpu_ticks() - cpu0) as f64 / ticks_per_s,
            peak_rss_kib: self.rss.finish(),
        }
    }
}

struct AcqRow {
    link: &'static str,
    summary: serde_json::Value,
    host: ProcStats,
    unit: Option<ProcStats>,
}

fn acquisition(quick: bool, dir: &Path) {
    const RATE_HZ: u32 = 10_000;
    // Sampling starts one cycle (2 s at the default 3 Hz, 6 steps) after `--duration`
    // starts counting: 62 s give 60 s of samples.
    let acquire_s: u32 = if quick { 10 } else { 60 };
    let duration_s = acquire_s + 2;
    println!(
        "\n## acquisition: `pumpbench run --duration {duration_s}` ({acquire_s} s of samples) at \
         {RATE_HZ} Hz × {CHANNELS} channels, one run per link, release binaries"
    );
    let ticks = clock_ticks_per_s();
    let common = |out: &Path| -> Vec<String> {
        [
            "--sample-rate-hz",
            &RATE_HZ.to_string(),
            "--duration",
            &duration_s.to_string(),
            "--quiet",
            "--json",
            "--overwrite",
            "--output",
        ]
        .iter()
        .map(|s| s.to_string())
        .chain(std::iter::once(out.display().to_string()))
        .collect()
    };
    let mut rows = Vec::new();

    let mut args = vec!["run".to_string(), "--sim".to_string()];
    args.extend(common(&fresh(dir, "acq-memory.mcap")));
    match run_host(&args, ticks) {
        Ok((summary, host)) => rows.push(AcqRow {
            link: "memory (--sim)",
            summary,
            host,
            unit: None,
        }),
        Err(e) => println!("memory (--sim): FAILED: {e}"),
    }

    match PtyUnit::start() {
        Ok(unit) => {
            let mut args: Vec<String> = [
                "run".to_string(),
                "--serial".to_string(),
                format!("{}@{PTY_BAUD}", unit.path),
                "--q-av-ul-s".to_string(),
                "0.15".to_string(),
                "--mean-factor".to_string(),
                "1".to_string(),
            ]
            .to_vec();
            args.extend(common(&fresh(dir, "acq-pty.mcap")));
            let host = run_host(&args, ticks);
            let unit = unit.stop(ticks);
            match host {
                Ok((summary, host)) => rows.push(AcqRow {
                    link: "pty (sim-unit --pty)",
                    summary,
                    host,
                    unit: Some(unit),
                }),
                Err(e) => println!("pty: FAILED: {e}"),
            }
        }
        Err(e) => println!("pty: FAILED: {e}"),
    }

    println!(
        "{:<22} {:>9} {:>11} {:>8} {:>7} {:>10} {:>8} {:>11} {:>11} {:>11} {:>11}",
        "link",
        "samples",
        "span×rate+1",
        "dropped",
        "CRC err",
        "acquired s",
        "wall s",
        "host CPU %",
        "unit CPU %",
        "host RSS MB",
        "unit RSS MB"
    );
    for r in &rows {
        let s = &r.summary;
        let num = |k: &str| s[k].as_u64().unwrap_or(u64::MAX);
        let acquired_s = s["duration_s"].as_f64().unwrap_or(f64::NAN);
        // One sample per period over the sampled span, both ends included.
        let expected = (acquired_s * f64::from(RATE_HZ)).round() as u64 + 1;
        println!(
            "{:<22} {:>9} {:>11} {:>8} {:>7} {:>10.2} {:>8.2} {:>11.1} {:>11} {:>11.1} {:>11}",
            r.link,
            num("samples"),
            expected,
            num("dropped"),
            num("crc_errors"),
            acquired_s,
            r.host.wall_s,
            r.host.cpu_percent_of_one_core(),
            r.unit.map_or("(in host)".to_string(), |u| format!(
                "{:.1}",
                u.cpu_percent_of_one_core()
            )),
            r.host.peak_rss_kib as f64 / 1024.0,
            r.unit.map_or("-".to_string(), |u| format!(
                "{:.1}",
                u.peak_rss_kib as f64 / 1024.0
            )),
        );
    }
    println!(
        "samples, dropped, CRC err, acquired s: the --json summary (`samples`, `dropped`, \
         `crc_errors`, `duration_s`); span×rate+1: one sample per period over the acquired \
         span, both ends. CPU % = (user + system CPU s of the process) / (its wall s) × 100, \
         i.e. % of one core; wall s covers start-up, the 0.5 s zero reading, the warm-up \
         cycle, the run and shutdown. pty: {PTY_BAUD} baud given (a pty ignores it)."
    );
}

// ----- 2. serial link ceiling over a pty ---------------------------------------------------

fn link_batch(sequence: u32, samples_per_channel: u32) -> UnitMsg {
    let n = (u32::from(CHANNELS) * samples_per_channel) as u16;
    let counts: Vec<u16> = (0..n)
        .map(|i| (i.wrapping_mul(37) ^ sequence as u16) & 0x0FFF)
        .collect();
    UnitMsg::SampleBatch(SampleBatch {
        t_first_us: UnitMicros(u64::from(sequence) * 1000),
        sample_period_us: 100,
        sequence,
        channel_count: CHANNELS,
        counts: SampleCounts::from_slice(&counts).expect("≤ 240 counts"),
    })
}

/// One run: (messages/s, wire bytes/s), or why it failed.
async fn link_run(samples_per_channel: u32, run_time: Duration) -> Result<(f64, f64), String> {
    let (master, slave) = SerialStream::pair().map_err(|e| format!("pty pair: {e}"))?;
    let path = slave.name().ok_or("the pty has no name")?;
    drop(slave);
    let (_htx, mut hrx) = open_serial::<HostMsg, UnitMsg>(&SerialSpec::new(path))
        .map_err(|e| format!("opening the slave: {e}"))?;
    let (mut dtx, _drx) = split_stream::<_, UnitMsg, HostMsg>(master);
    let frame_len = FrameBuf::encode(&link_batch(0, samples_per_channel))
        .map_err(|e| format!("encode: {e:?}"))?
        .as_bytes()
        .len() as f64;
    let mut writer = tokio::spawn(async move {
        let mut seq = 0u32;
        let t0 = Instant::now();
        while t0.elapsed() < run_time {
            if dtx
                .send(&link_batch(seq, samples_per_channel))
                .await
                .is_err()
            {
                break;
            }
            seq = seq.wrapping_add(1);
        }
        (seq, dtx)
    });
    let t0 = Instant::now();
    let mut received = 0u32;
    let (sent, _dtx) = loop {
        tokio::select! {
            r = hrx.recv() => match r {
                Ok(UnitMsg::SampleBatch(b)) if b.sequence == received => received += 1,
                other => return Err(format!("batch {received}: got {other:?}")),
            },
            done = &mut writer => break done.map_err(|e| e.to_string())?,
        }
    };
    while received < sent {
        match tokio::time::timeout(Duration::from_secs(2), hrx.recv()).await {
            Ok(Ok(UnitMsg::SampleBatch(b))) if b.sequence == received => received += 1,
            other => return Err(format!("draining at batch {received}: {other:?}")),
        }
    }
    let secs = t0.elapsed().as_secs_f64();
    let s = hrx.stats();
    if (s.crc_errors, s.decode_errors) != (0, 0) {
        return Err(format!("link errors: {s:?}"));
    }
    let msgs = f64::from(received) / secs;
    Ok((msgs, msgs * frame_len))
}

fn link(quick: bool) {
    let (runs, run_time) = if quick {
        (3, Duration::from_millis(500))
    } else {
        (5, Duration::from_millis(1500))
    };
    println!(
        "\n## link: serial framing over a pty, writer as fast as the pty takes frames, \
         {runs} runs × {:.1} s, medians",
        run_time.as_secs_f64()
    );
    println!(
        "{:<26} {:>10} {:>22} {:>18} {:>20}",
        "batch", "msg/s", "samples/s per channel", "MB/s on the wire", "921,600-baud msg/s"
    );
    let rt = runtime();
    for spc in [20u32, 48] {
        let (mut m, mut b) = (Vec::new(), Vec::new());
        for _ in 0..runs {
            match rt.block_on(link_run(spc, run_time)) {
                Ok((msgs, bytes)) => {
                    m.push(msgs);
                    b.push(bytes);
                }
                Err(e) => println!("5 ch × {spc}: FAILED: {e}"),
            }
        }
        if m.is_empty() {
            continue;
        }
        let frame = b[0] / m[0];
        let (mm, mb) = (median(m), median(b));
        println!(
            "{:<26} {:>10.0} {:>22.0} {:>18.2} {:>20.0}",
            format!("5 ch × {spc} samples"),
            mm,
            mm * f64::from(spc),
            mb / 1e6,
            92_160.0 / frame
        );
    }
}

// ----- 3. recorder throughput --------------------------------------------------------------

/// Counts per batch: 5 channels × 48 samples (a full serial batch).
const RECORDER_COUNTS_PER_BATCH: usize = 240;

/// Sensor-like raw batches (a slow pressure wave plus a few counts of noise), converted
/// from unit batches exactly as the session records them.
fn recorder_batches(n: u32) -> Vec<RawBatch> {
    let mut noise = 0x2545_f491_u32;
    (0..n)
        .map(|i| {
            let counts: Vec<u16> = (0..RECORDER_COUNTS_PER_BATCH)
                .map(|k| {
                    noise ^= noise << 13;
                    noise ^= noise >> 17;
                    noise ^= noise << 5;
                    let s = (i as usize * 48 + k / 5) as f64;
                    let base = 2048.0 + 800.0 * (s * 2.0 * std::f64::consts::PI / 6000.0).sin();
                    (base as i32 + (noise % 9) as i32 - 4) as u16
                })
                .collect();
            RawBatch::from(&SampleBatch {
                t_first_us: UnitMicros(u64::from(i) * 48_000),
                sample_period_us: 1000,
                sequence: i,
                channel_count: CHANNELS,
                counts: SampleCounts::from_slice(&counts).expect("240 counts fit"),
            })
        })
        .collect()
}

/// The bare mcap writer with the recorder's options, serializing in the loop (or writing
/// pre-encoded JSON). Returns the wall time in s.
fn bare_mcap(path: &Path, batches: &[RawBatch], pre_encoded: Option<&[Vec<u8>]>) -> f64 {
    let options = RecorderOptions::default();
    let start = std::time::Instant::now();
    let file = File::create(path).expect("create");
    let mut w = options
        .mcap_write_options()
        .create(BufWriter::with_capacity(64 * 1024, file))
        .expect("mcap writer");
    let topic = RawBatch::TOPIC;
    let schema = serde_json::to_vec(&topic.json_schema()).expect("schema");
    let sid = w
        .add_schema(topic.schema_name(), "jsonschema", &schema)
        .expect("schema");
    let cid = w
        .add_channel(sid, topic.name(), "json", &BTreeMap::new())
        .expect("channel");
    for (i, b) in batches.iter().enumerate() {
        let header = mcap::records::MessageHeader {
            channel_id: cid,
            sequence: i as u32,
            log_time: b.t0_us * 1000,
            publish_time: b.t0_us * 1000,
        };
        match pre_encoded {
            Some(enc) => w.write_to_known_channel(&header, &enc[i]).expect("write"),
            None => {
                let data = serde_json::to_vec(b).expect("encode");
                w.write_to_known_channel(&header, &data).expect("write");
            }
        }
    }
    w.finish().expect("finish");
    drop(w);
    start.elapsed().as_secs_f64()
}

/// The pumpbench recorder: `record_blocking` for every batch, then `close`. Returns the
/// wall time in s and the messages it dropped.
fn recorder_run(path: &Path, batches: &[RawBatch]) -> (f64, u64) {
    let start = std::time::Instant::now();
    let rec = Recorder::create(path, &RunMetadata::default()).expect("recorder");
    for b in batches {
        rec.record_blocking(Nanos::from_us(b.t0_us), b)
            .expect("record");
    }
    let summary = rec.close().expect("close");
    (start.elapsed().as_secs_f64(), summary.stats.total_dropped())
}

fn recorder(quick: bool, dir: &Path) {
    let (runs, n) = if quick { (3, 10_000) } else { (7, 40_000) };
    let data = recorder_batches(n);
    let encoded: Vec<Vec<u8>> = data
        .iter()
        .map(|b| serde_json::to_vec(b).expect("encode"))
        .collect();
    let json_bytes: usize = encoded.iter().map(Vec::len).sum();
    let counts = f64::from(n) * RECORDER_COUNTS_PER_BATCH as f64;
    let samples = counts / f64::from(CHANNELS);
    println!(
        "\n## recorder: {n} raw batches ({CHANNELS} ch × 48 samples, {:.1} MB of JSON) into \
         zstd-chunked MCAP, {runs} runs alternating, medians",
        json_bytes as f64 / 1e6
    );
    let ticks = clock_ticks_per_s();
    // Wall s and CPU s (all threads of this process) of one writer run.
    let measure = |f: &mut dyn FnMut() -> f64| {
        let c0 = own_cpu_ticks();
        let wall = f();
        (wall, (own_cpu_ticks() - c0) as f64 / ticks)
    };
    let (mut bare, mut pre, mut rec) = (vec![], vec![], vec![]);
    let (mut size_bare, mut size_rec) = (0, 0);
    for _ in 0..runs {
        let p = fresh(dir, "bare.mcap");
        bare.push(measure(&mut || bare_mcap(&p, &data, None)));
        size_bare = std::fs::metadata(&p).map_or(0, |m| m.len());
        let p = fresh(dir, "bare-pre.mcap");
        pre.push(measure(&mut || bare_mcap(&p, &data, Some(&encoded))));
        let p = fresh(dir, "recorder.mcap");
        let mut dropped = 0;
        rec.push(measure(&mut || {
            let (t, d) = recorder_run(&p, &data);
            dropped = d;
            t
        }));
        size_rec = std::fs::metadata(&p).map_or(0, |m| m.len());
        let written = Recording::open(&p)
            .ok()
            .and_then(|r| r.counts().ok())
            .and_then(|c| c.get(Topic::UnitRawBatch.name()).copied());
        if dropped != 0 || written != Some(u64::from(n)) {
            println!("recorder: FAILED: {dropped} dropped, {written:?} of {n} batches in the file");
        }
    }
    println!(
        "{:<36} {:>10} {:>13} {:>11} {:>12} {:>13} {:>14}",
        "writer",
        "median ms",
        "CPU ms (all)",
        "M samples/s",
        "M counts/s",
        "MB/s JSON in",
        "MB/s file out"
    );
    let row = |name: &str, runs: &[(f64, f64)], size: u64| {
        let t = median(runs.iter().map(|r| r.0).collect());
        let cpu = median(runs.iter().map(|r| r.1).collect());
        println!(
            "{:<36} {:>10.1} {:>13.0} {:>11.3} {:>12.2} {:>13.1} {:>14.2}",
            name,
            t * 1e3,
            cpu * 1e3,
            samples / t / 1e6,
            counts / t / 1e6,
            json_bytes as f64 / t / 1e6,
            size as f64 / t / 1e6
        );
        t
    };
    let mb = row("bare mcap, serializing in the loop", &bare, size_bare);
    let mp = row("bare mcap, pre-encoded JSON", &pre, size_bare);
    let mr = row("Recorder (record_blocking + close)", &rec, size_rec);
    let paired = median(bare.iter().zip(&rec).map(|(b, r)| b.0 / r.0).collect());
    println!(
        "throughput ratio Recorder / bare mcap: {:.2} (ratio of medians; median of the {runs} \
         paired runs {paired:.2}; target ≥ 0.80); against the pre-encoded bare writer {:.2}; \
         files {size_rec} B / {size_bare} B. The Recorder encodes on the caller's thread and \
         compresses and writes on its own, so a free second core raises its ratio.",
        mb / mr,
        mp / mr
    );
}

// ----- 4. step-edge timing ---------------------------------------------------------------

/// A StepEvent seen at a point of the path, with the tokio (monotonic) time it passed.
#[derive(Debug, Clone, Copy)]
struct EdgeSeen {
    at: Instant,
    t_edge_us: u64,
    step_index: u8,
    vented: bool,
}

type EdgeLog = Arc<Mutex<Vec<EdgeSeen>>>;

fn log_edge(log: &EdgeLog, msg: &UnitMsg) {
    if let UnitMsg::StepEvent {
        step_index,
        t_edge_us,
        lines,
        ..
    } = msg
    {
        let seen = EdgeSeen {
            at: Instant::now(),
            t_edge_us: t_edge_us.0,
            step_index: *step_index,
            vented: *lines == LineStates::VENTED,
        };
        log.lock().unwrap_or_else(|p| p.into_inner()).push(seen);
    }
}

/// The unit's sender, timestamping each StepEvent as the unit hands it to the link.
struct TimedTx<T> {
    inner: T,
    log: EdgeLog,
}

impl<T: MsgTx<UnitMsg>> MsgTx<UnitMsg> for TimedTx<T> {
    async fn send(&mut self, msg: &UnitMsg) -> Result<(), LinkError> {
        log_edge(&self.log, msg);
        self.inner.send(msg).await
    }
}

/// The host's receiver, timestamping each StepEvent as the link hands it to the session.
struct TimedRx<R> {
    inner: R,
    log: EdgeLog,
}

impl<R: MsgRx<UnitMsg>> MsgRx<UnitMsg> for TimedRx<R> {
    async fn recv(&mut self) -> Result<UnitMsg, LinkError> {
        let msg = self.inner.recv().await?;
        log_edge(&self.log, &msg);
        Ok(msg)
    }

    fn stats(&self) -> LinkStats {
        self.inner.stats()
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum EdgeLink {
    Memory,
    Pty,
}

impl EdgeLink {
    fn label(self) -> &'static str {
        match self {
            EdgeLink::Memory => "memory (as run --sim)",
            EdgeLink::Pty => "pty (as sim-unit --pty + run --serial)",
        }
    }
}

/// What one step-edge run is.
#[derive(Debug, Clone, Copy)]
struct EdgeSetup {
    link: EdgeLink,
    sample_rate_hz: u32,
    step_period_us: u32,
    edges: usize,
}

impl EdgeSetup {
    fn step_us(&self) -> u64 {
        u64::from(self.step_period_us)
    }

    fn step_rate_hz(&self) -> f64 {
        1e6 / f64::from(self.step_period_us)
    }
}

/// What the bench's host does: `pumpbench run`'s sequence (the session's own sequencer:
/// Hello, Configure, the warm-up edge now, Start at the warm-up edge + one cycle, the
/// duration, Stop, Vent, a 300 ms drain; heartbeats every 100 ms) without the zero
/// reading, which happens before the run.
struct HostPlan {
    unit_config: UnitConfig,
    warm_up: LineStates,
    steps: usize,
    duration: Duration,
}

/// The plan, core and recorder as `pumpbench run` sets them up (pump I, 30 kPa, the
/// paper's sequence, Q_av given), for `setup`.
fn host_parts(setup: &EdgeSetup, recording: &Path) -> (HostPlan, HostCore, Recorder) {
    let sequence = Sequence::default();
    let steps = sequence.len();
    let p0_pa = 30e3;
    let table = unit_table(&sequence).expect("6 steps fit");
    let unit_config = UnitConfig {
        p0_pa: [p0_pa as i32; 3],
        pressure_limit_pa: 80_000,
        sample_rate_hz: setup.sample_rate_hz,
        channel_mask: ChannelMask::ALL,
        samples_per_batch: SAMPLES_PER_BATCH,
        sequence: table,
        step_period_us: setup.step_period_us,
        heartbeat_timeout_ms: 500,
    };
    let plan = HostPlan {
        unit_config,
        warm_up: line_states(sequence.warm_up_states()),
        steps,
        // Start is one cycle after the warm-up edge; then `edges` edges and a margin.
        duration: Duration::from_micros(
            (setup.edges as u64 + 2 * steps as u64 + 10) * setup.step_us(),
        ),
    };
    let core = HostCore::new(CoreConfig::new(
        Pump::preset(Preset::I),
        Drive {
            p0_pa,
            freq_hz: setup.step_rate_hz(),
            sequence,
        },
        setup.sample_rate_hz,
        QavMode::Given {
            q_av_m3_s: 0.15 * M3_PER_UL,
        },
    ))
    .expect("host core");
    let options = RecorderOptions {
        overwrite: true,
        ..RecorderOptions::default()
    };
    let recorder =
        Recorder::create_with(recording, &RunMetadata::default(), &options).expect("recorder");
    (plan, core, recorder)
}

/// The bench's host on one link: the session itself (`run_session`: the sans-IO
/// sequencer, the real `HostCore` and the event bus into the recorder), with the zero
/// reading left out (it happens before the run).
async fn host_session<T, R>(
    plan: &HostPlan,
    core: &mut HostCore,
    tx: T,
    rx: R,
    recorder: RecordSender,
) -> Result<(), String>
where
    T: MsgTx<HostMsg>,
    R: MsgRx<UnitMsg> + 'static,
{
    let cfg = SessionConfig::new(SequencerConfig {
        reconnect: ReconnectPolicy::NEVER,
        reconnects: false,
        ..RunOptions::default().sequencer_config(
            plan.unit_config.clone(),
            plan.warm_up,
            plan.steps,
            Some(plan.duration),
        )
    });
    let mut bus = EventBus::new(Nanos::now_unix().0, None);
    bus.subscribe(Box::new(RecorderSubscriber::new(
        recorder.clone(),
        Default::default(),
        false,
    )));
    let (end, _) = run_session(
        cfg,
        core,
        OnceLink::new(tx, rx),
        None,
        &mut bus,
        Some(recorder),
        CancellationToken::new(),
    )
    .await;
    bus.finish();
    match end {
        SessionEnd::Completed => Ok(()),
        other => Err(other.to_string()),
    }
}

/// The simulated unit as `run --sim` builds it (pump I, 2 mV noise).
fn edge_unit() -> SimUnit {
    let mut settings = UnitSettings::new(Pump::preset(Preset::I));
    settings.sensors.noise_v = 0.002;
    settings.seed = 1;
    SimUnit::new(settings).expect("simulated unit")
}

/// Where the unit clock sits on the tokio clock: (instant, unit time there).
type ClockAnchor = Arc<Mutex<Option<(Instant, UnitMicros)>>>;

fn anchor_setter(anchor: &ClockAnchor) -> impl FnOnce(Instant, UnitMicros) {
    let anchor = anchor.clone();
    move |at, base| *anchor.lock().unwrap_or_else(|p| p.into_inner()) = Some((at, base))
}

struct EdgeLogs {
    emitted: Vec<EdgeSeen>,
    arrived: Vec<EdgeSeen>,
    anchor: Option<(Instant, UnitMicros)>,
    samples: u64,
    lost_samples: u64,
}

/// Runs the host against the unit over `setup.link`, logging StepEvents on both sides.
fn edge_session(setup: &EdgeSetup, recording: &Path) -> Result<EdgeLogs, String> {
    let emitted: EdgeLog = Arc::default();
    let arrived: EdgeLog = Arc::default();
    let anchor: ClockAnchor = Arc::default();
    let (plan, mut core, recorder) = host_parts(setup, recording);
    let unit_cancel = CancellationToken::new();
    let rt = runtime();
    match setup.link {
        EdgeLink::Memory => rt.block_on(async {
            // As `run --sim`: the unit and the host joined on one task, 1 MiB pipe.
            let (host, unit_side) = memory_link(1 << 20);
            let unit = edge_unit();
            let tx = TimedTx {
                inner: faulty_unit_tx(unit_side.0, unit.faults()),
                log: emitted.clone(),
            };
            let unit_fut = run_unit_with_clock(
                unit,
                tx,
                unit_side.1,
                unit_cancel.clone(),
                anchor_setter(&anchor),
            );
            let host_fut = async {
                let rx = TimedRx {
                    inner: host.1,
                    log: arrived.clone(),
                };
                let end = host_session(&plan, &mut core, host.0, rx, recorder.sender()).await;
                unit_cancel.cancel();
                end
            };
            let (end, unit_end) = tokio::join!(host_fut, unit_fut);
            unit_end.map_err(|e| format!("unit: {e}"))?;
            end
        })?,
        EdgeLink::Pty => {
            // As `sim-unit --pty`: the unit on its own thread and current-thread runtime,
            // serving on the master; the host opens the slave path as a serial port.
            let (path_tx, path_rx) = std::sync::mpsc::channel::<Result<String, String>>();
            let unit_thread = {
                let emitted = emitted.clone();
                let anchor = anchor.clone();
                let unit_cancel = unit_cancel.clone();
                std::thread::spawn(move || -> Result<(), String> {
                    let rt = tokio::runtime::Builder::new_current_thread()
                        .enable_all()
                        .build()
                        .map_err(|e| e.to_string())?;
                    rt.block_on(async {
                        let (master, slave) = match SerialStream::pair() {
                            Ok(p) => p,
                            Err(e) => {
                                let e = format!("pty pair: {e}");
                                let _ = path_tx.send(Err(e.clone()));
                                return Err(e);
                            }
                        };
                        let path = slave
                            .name()
                            .ok_or_else(|| "the pty has no name".to_string());
                        let _ = path_tx.send(path);
                        let (tx, rx) = split_stream::<_, UnitMsg, HostMsg>(master);
                        let unit = edge_unit();
                        let tx = TimedTx {
                            inner: faulty_unit_tx(tx, unit.faults()),
                            log: emitted,
                        };
                        let outcome =
                            run_unit_with_clock(unit, tx, rx, unit_cancel, anchor_setter(&anchor))
                                .await;
                        drop(slave);
                        outcome.map(|_| ()).map_err(|e| format!("unit: {e}"))
                    })
                })
            };
            let host_end = match path_rx.recv() {
                Ok(Ok(path)) => rt.block_on(async {
                    let spec = SerialSpec {
                        path,
                        baud: PTY_BAUD,
                    };
                    let (tx, rx) = open_serial::<HostMsg, UnitMsg>(&spec)
                        .map_err(|e| format!("opening {spec}: {e}"))?;
                    let rx = TimedRx {
                        inner: rx,
                        log: arrived.clone(),
                    };
                    host_session(&plan, &mut core, tx, rx, recorder.sender()).await
                }),
                Ok(Err(e)) => Err(e),
                Err(_) => Err("the unit thread ended early".to_string()),
            };
            unit_cancel.cancel();
            let unit_end = unit_thread
                .join()
                .map_err(|_| "the unit thread panicked".to_string())?;
            host_end?;
            unit_end?;
        }
    }
    drop(rt);
    let stats = recorder
        .close()
        .map_err(|e| format!("recorder: {e}"))?
        .stats;
    if stats.total_dropped() > 0 {
        return Err(format!(
            "the recorder dropped {} messages",
            stats.total_dropped()
        ));
    }
    let take = |log: &EdgeLog| std::mem::take(&mut *log.lock().unwrap_or_else(|p| p.into_inner()));
    let anchor = *anchor.lock().unwrap_or_else(|p| p.into_inner());
    Ok(EdgeLogs {
        emitted: take(&emitted),
        arrived: take(&arrived),
        anchor,
        samples: core.samples(),
        lost_samples: core.lost_samples(),
    })
}

/// Nearest-rank p50 and p99, max and min of a set of values.
struct Spread {
    p50: f64,
    p99: f64,
    max: f64,
    min: f64,
}

impl Spread {
    fn of(mut v: Vec<f64>) -> Option<Spread> {
        if v.is_empty() {
            return None;
        }
        v.sort_by(f64::total_cmp);
        Some(Spread {
            p50: percentile(&v, 50.0),
            p99: percentile(&v, 99.0),
            max: v[v.len() - 1],
            min: v[0],
        })
    }
}

fn print_spread(label: &str, s: Option<Spread>) {
    match s {
        Some(s) => println!(
            "  {label:<52} p50 {:>9.1} µs   p99 {:>9.1} µs   max {:>9.1} µs   (min {:>8.1} µs)",
            s.p50, s.p99, s.max, s.min
        ),
        None => println!("  {label:<52} no data"),
    }
}

fn edge_report(setup: &EdgeSetup, logs: &EdgeLogs) {
    let steps = Sequence::default().len() as u64;
    let step_us = setup.step_us();
    let tick_us = (1e6 / f64::from(setup.sample_rate_hz)).round() * f64::from(SAMPLES_PER_BATCH);
    let tick_ms = tick_us.clamp(1_000.0, 10_000.0) / 1e3;
    println!(
        "[{}, {} Hz × {CHANNELS} ch sampling, unit tick {tick_ms:.1} ms, steps every {} µs] \
         host: {} samples, {} lost",
        setup.link.label(),
        setup.sample_rate_hz,
        setup.step_period_us,
        logs.samples,
        logs.lost_samples
    );
    // The run's origin: the warm-up edge (a command edge with the lines not vented).
    let Some(origin) = logs
        .emitted
        .iter()
        .find(|e| e.step_index == u8::MAX && !e.vented)
        .map(|e| e.t_edge_us)
    else {
        println!("  FAILED: no warm-up edge");
        return;
    };
    let Some((start, base)) = logs.anchor else {
        println!("  FAILED: the unit clock was not reported");
        return;
    };
    let edges: Vec<&EdgeSeen> = logs
        .emitted
        .iter()
        .filter(|e| e.t_edge_us > origin && u64::from(e.step_index) < steps)
        .take(setup.edges)
        .collect();
    let arrivals: BTreeMap<u64, Instant> =
        logs.arrived.iter().map(|e| (e.t_edge_us, e.at)).collect();
    let (mut unit_err, mut emit_late, mut link_lat, mut total) =
        (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    let mut missing = 0usize;
    for (k, e) in edges.iter().enumerate() {
        // Start at origin + one cycle, then one edge per step period.
        let scheduled_us = origin + (steps + k as u64) * step_us;
        unit_err.push(e.t_edge_us as f64 - scheduled_us as f64);
        let scheduled_at = start + Duration::from_micros(scheduled_us.saturating_sub(base.0));
        emit_late.push(signed_us(e.at, scheduled_at));
        match arrivals.get(&e.t_edge_us) {
            Some(&at) => {
                link_lat.push(signed_us(at, e.at));
                total.push(signed_us(at, scheduled_at));
            }
            None => missing += 1,
        }
    }
    let short = if edges.len() < setup.edges {
        format!(" (FEWER than the {} asked for)", setup.edges)
    } else {
        String::new()
    };
    println!(
        "  {} edges{short}, {missing} not seen by the host",
        edges.len()
    );
    print_spread("(a) unit edge − schedule, unit clock", Spread::of(unit_err));
    print_spread(
        "(b) unit emitted − scheduled, wall clock",
        Spread::of(emit_late),
    );
    print_spread(
        "(c) host link receiver − unit emitted, wall clock",
        Spread::of(link_lat),
    );
    print_spread(
        "(b+c) host link receiver − scheduled, wall clock",
        Spread::of(total),
    );
}

fn edges(quick: bool, dir: &Path) {
    let edges = if quick { 200 } else { 1000 };
    // ≈ 49.2 Hz: not a multiple of the unit's tick (4 or 10 ms), so the edges fall at every
    // phase of it (at a commensurate period such as 200 ms, every edge of a run has the
    // same phase, fixed by when the warm-up command arrived).
    let step_period_us = 20_333;
    println!(
        "\n## edges: {edges} step edges, one every {step_period_us} µs (paper's 6-step table), \
         through the unit task and a host with HostCore + Recorder; nearest-rank percentiles"
    );
    for link in [EdgeLink::Memory, EdgeLink::Pty] {
        for sample_rate_hz in [10_000, 1_000] {
            let setup = EdgeSetup {
                link,
                sample_rate_hz,
                step_period_us,
                edges,
            };
            let recording = fresh(dir, "edges.mcap");
            match edge_session(&setup, &recording) {
                Ok(logs) => edge_report(&setup, &logs),
                Err(e) => println!("[{}, {sample_rate_hz} Hz] FAILED: {e}", link.label()),
            }
        }
    }
    println!(
        "(a) the StepEvent's t_edge_us against origin + (6 + k)·step period (origin = the \
         warm-up edge); (b) the tokio time the unit handed the StepEvent to its link against \
         the scheduled time mapped to the tokio clock with the unit clock's start \
         (run_unit_with_clock); (c) the tokio time the host's link receiver returned it. \
         The unit applies edges exactly on its own clock; its task wakes at every due edge, \
         so (b) is tokio's 1 ms timer resolution plus scheduling."
    );
}

// ----- main --------------------------------------------------------------------------------

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let quick = args.iter().any(|a| a == "--quick");
    // `cargo bench` passes `--bench`; other dashed arguments are ignored too.
    let filters: Vec<&str> = args
        .iter()
        .filter(|a| !a.starts_with('-'))
        .map(String::as_str)
        .collect();
    let wanted = |name: &str| filters.is_empty() || filters.iter().any(|f| name.contains(f));
    let dir = scratch_dir();
    let cores = std::thread::available_parallelism().map_or(0, |n| n.get());
    let load = || {
        std::fs::read_to_string("/proc/loadavg")
            .ok()
            .and_then(|s| s.split_whitespace().next().map(str::to_string))
            .unwrap_or_else(|| "?".into())
    };
    println!(
        "pumpbench service benchmarks{} (cargo bench --bench service -- [--quick] \
         [acquisition] [link] [recorder] [edges])",
        if quick { ", --quick" } else { "" }
    );
    if wanted("acquisition") {
        println!(
            "\n(1-min load average before `acquisition`: {} on {} cores)",
            load(),
            cores
        );
        acquisition(quick, &dir);
    }
    if wanted("link") {
        println!(
            "\n(1-min load average before `link`: {} on {} cores)",
            load(),
            cores
        );
        link(quick);
    }
    if wanted("recorder") {
        println!(
            "\n(1-min load average before `recorder`: {} on {} cores)",
            load(),
            cores
        );
        recorder(quick, &dir);
    }
    if wanted("edges") {
        println!(
            "\n(1-min load average before `edges`: {} on {} cores)",
            load(),
            cores
        );
        edges(quick, &dir);
    }
    let _ = std::fs::remove_dir_all(&dir);
}
