//! Time order (issue 19): `replay`, `fit`, `plot` and `export` take a recording's messages by
//! log time, whatever the order of its channels and chunks in the file. MCAP does not
//! promise order across channels, so the test input is written the way another program
//! would write it: the `mcap` crate's own writer (not pumpbench's), the channels defined in
//! another order, the messages of every 2 s shuffled across channels, and small chunks
//! whose time ranges overlap. Its results must be those of the recording as pumpbench wrote
//! it, and that recording replays exactly.

use std::{
    collections::BTreeMap,
    path::{Path, PathBuf},
    sync::Arc,
};

use rand::{seq::SliceRandom, SeedableRng};

use crate::harness::{bin, scratch_dir};

fn ok(args: &[&str], files: &[&Path]) -> Vec<u8> {
    let mut c = bin();
    c.arg(args[0]);
    for f in files {
        c.arg(f);
    }
    let o = c.args(&args[1..]).output().unwrap();
    assert!(
        o.status.success(),
        "{args:?}: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    o.stdout
}

fn json(args: &[&str], files: &[&Path]) -> serde_json::Value {
    serde_json::from_slice(&ok(args, files)).unwrap()
}

/// A 40-s virtual-clock run of pump III with its simulated balance (Q_av from the balance:
/// its readings are the messages recorded after later ones).
fn record(out: &Path) {
    let o = bin()
        .args([
            "run",
            "--sim",
            "--sim-clock",
            "virtual",
            "--seed",
            "11",
            "--pump",
            "III",
            "--freq-hz",
            "5",
            "--duration",
            "40",
            "--quiet",
            "--overwrite",
            "--output",
        ])
        .arg(out)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
}

/// `src` rewritten by the `mcap` crate's writer: the same metadata, schemas and messages
/// (log and publish times, sequences), the channels added in reverse topic order, the
/// messages of each 2-s window of log time shuffled across channels, chunks of about
/// 16 KiB (so that chunks overlap in time). Returns (messages whose log time is before the
/// one written before them, pairs of chunks whose time ranges overlap).
fn rewrite_shuffled(src: &Path, dst: &Path, seed: u64) -> (usize, usize) {
    let bytes = std::fs::read(src).unwrap();
    let meta = pumpbench_record::Recording::open(src)
        .unwrap()
        .metadata()
        .unwrap();
    let mut msgs: Vec<mcap::Message> = mcap::MessageStream::new(&bytes)
        .unwrap()
        .map(Result::unwrap)
        .collect();
    let mut w = mcap::WriteOptions::new()
        .chunk_size(Some(16 << 10))
        .library("mcap-rust (time-order test)")
        .create(std::io::Cursor::new(Vec::new()))
        .unwrap();
    for (name, m) in &meta {
        w.write_metadata(&mcap::records::Metadata {
            name: name.clone(),
            metadata: m.clone(),
        })
        .unwrap();
    }
    // Channels in reverse topic order, so that their ids differ from pumpbench's.
    let mut channels: BTreeMap<String, Arc<mcap::Channel>> = BTreeMap::new();
    for m in &msgs {
        channels
            .entry(m.channel.topic.clone())
            .or_insert_with(|| m.channel.clone());
    }
    let mut ids: BTreeMap<String, u16> = BTreeMap::new();
    for (topic, c) in channels.iter().rev() {
        let s = c.schema.as_ref().unwrap();
        let sid = w.add_schema(&s.name, &s.encoding, &s.data).unwrap();
        let cid = w
            .add_channel(sid, topic, &c.message_encoding, &BTreeMap::new())
            .unwrap();
        ids.insert(topic.clone(), cid);
    }
    // Shuffle within windows of 2 s of log time.
    let mut rng = rand_pcg::Pcg64::seed_from_u64(seed);
    let t0 = msgs.iter().map(|m| m.log_time).min().unwrap();
    let window = |m: &mcap::Message| (m.log_time - t0) / 2_000_000_000;
    msgs.sort_by_key(|m| window(m));
    let mut out: Vec<mcap::Message> = Vec::with_capacity(msgs.len());
    let mut start = 0;
    while start < msgs.len() {
        let k = window(&msgs[start]);
        let end = start + msgs[start..].iter().take_while(|m| window(m) == k).count();
        let mut part = msgs[start..end].to_vec();
        part.shuffle(&mut rng);
        out.extend(part);
        start = end;
    }
    let mut back = 0;
    let mut last = 0u64;
    for m in &out {
        if m.log_time < last {
            back += 1;
        }
        last = m.log_time;
        w.write_to_known_channel(
            &mcap::records::MessageHeader {
                channel_id: ids[&m.channel.topic],
                sequence: m.sequence,
                log_time: m.log_time,
                publish_time: m.publish_time,
            },
            &m.data,
        )
        .unwrap();
    }
    w.finish().unwrap();
    let written = w.into_inner().into_inner();
    std::fs::write(dst, &written).unwrap();
    let summary = mcap::Summary::read(&written).unwrap().unwrap();
    let ranges: Vec<(u64, u64)> = summary
        .chunk_indexes
        .iter()
        .map(|c| (c.message_start_time, c.message_end_time))
        .collect();
    let overlaps = ranges.windows(2).filter(|p| p[1].0 <= p[0].1).count();
    (back, overlaps)
}

/// The values of a fit's JSON that must not depend on the order of the file.
fn fitted(v: &serde_json::Value) -> Vec<(String, f64, f64)> {
    v["params"]
        .as_array()
        .unwrap()
        .iter()
        .map(|p| {
            (
                p["name"].as_str().unwrap().to_string(),
                p["fitted"].as_f64().unwrap(),
                p["stderr_total"].as_f64().unwrap_or(f64::NAN),
            )
        })
        .collect()
}

#[test]
fn a_recording_with_its_channels_and_chunks_out_of_order_gives_the_same_results() {
    let d = scratch_dir("cli-time-order", "shuffled");
    let a: PathBuf = d.join("as-recorded.mcap");
    let b: PathBuf = d.join("shuffled.mcap");
    record(&a);
    let (back, overlaps) = rewrite_shuffled(&a, &b, 7);
    // The rewritten file is out of order across channels and its chunks overlap in time.
    assert!(back > 1000, "{back} messages before the one written before");
    assert!(overlaps > 10, "{overlaps} overlapping chunk pairs");

    // The recording as pumpbench wrote it replays exactly, and so does the shuffled one.
    let ra = json(&["replay", "--json", "--quiet"], &[&a]);
    let rb = json(&["replay", "--json", "--quiet"], &[&b]);
    for r in [&ra, &rb] {
        let diffs = r["recomputed_max_abs_diff"].as_object().unwrap();
        assert!(!diffs.is_empty(), "{r}");
        for (k, v) in diffs {
            assert_eq!(v.as_f64(), Some(0.0), "{k}: {r}");
        }
        assert_eq!(r["q_av_source"], "balance", "{r}");
        assert!(r["q_av_balance_ul_s"].as_f64().is_some(), "{r}");
    }
    // Everything the replay says but the file's name.
    let (mut ra, mut rb) = (ra, rb);
    for r in [&mut ra, &mut rb] {
        r.as_object_mut().unwrap().remove("output");
    }
    assert_eq!(ra, rb);

    // The fit: the same parameters and intervals.
    let fa = json(
        &["fit", "--json", "--quiet", "--params", "e-kpa,eta-kpa-s"],
        &[&a],
    );
    let fb = json(
        &["fit", "--json", "--quiet", "--params", "e-kpa,eta-kpa-s"],
        &[&b],
    );
    assert_eq!(fitted(&fa), fitted(&fb), "{fa}\n{fb}");
    assert_eq!(fa["q_av_balance_ul_s"], fb["q_av_balance_ul_s"]);

    // The export: the same rows (by time), every topic in one table.
    let export = |f: &Path| {
        ok(
            &[
                "export",
                "--topic",
                "/signal/q_measured",
                "--topic",
                "/balance/reading",
                "--topic",
                "/unit/step",
                "--format",
                "csv",
                "--output",
                "-",
            ],
            &[f],
        )
    };
    let (ea, eb) = (export(&a), export(&b));
    assert!(ea.len() > 10_000);
    assert!(ea == eb, "the exports differ");

    // The cycle plot replays the run too: the same picture.
    let plot = |f: &Path, svg: &Path| {
        ok(
            &[
                "plot",
                "--title",
                "one run",
                "--overwrite",
                "--output",
                svg.to_str().unwrap(),
            ],
            &[f],
        );
        std::fs::read(svg).unwrap()
    };
    let (pa, pb) = (plot(&a, &d.join("a.svg")), plot(&b, &d.join("b.svg")));
    assert!(pa == pb, "the plots differ");
    if std::env::var_os("PUMPBENCH_KEEP_SCRATCH").is_none() {
        std::fs::remove_dir_all(&d).unwrap();
    }
}
