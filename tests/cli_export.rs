//! `pumpbench export`: any topic of a recording at its full rate as CSV, with the documented
//! header; raw batches one row per sample; several topics with a `topic` column; refusals.

use std::path::PathBuf;
use std::process::Command;

fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_pumpbench"))
}

fn recording() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("recordings/pump3-30kpa-5hz-faults.mcap")
}

fn export(topics: &[&str]) -> String {
    let mut c = bin();
    c.arg("export").arg(recording());
    for t in topics {
        c.args(["--topic", t]);
    }
    let o = c
        .args(["--format", "csv", "--output", "-"])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    String::from_utf8(o.stdout).unwrap()
}

fn counts() -> std::collections::BTreeMap<String, u64> {
    pumpbench_record::Recording::open(recording())
        .unwrap()
        .counts()
        .unwrap()
}

#[test]
fn per_sample_topics_have_one_row_per_message_and_their_header() {
    let n = counts();
    for (topic, header) in [
        ("/signal/q_measured", "t_s,q_ul_s,calibrated"),
        ("/model/q", "t_s,q_out_ul_s,q_in_ul_s,q_v1_ul_s,q_c_ul_s,q_v2_ul_s"),
        ("/signal/delta_p", "t_s,p_a_pa,p_b_pa,delta_p_pa"),
        (
            "/lines/pressure",
            "t_s,measured_v1_kpa,measured_c_kpa,measured_v2_kpa,model_v1_kpa,model_c_kpa,model_v2_kpa",
        ),
        ("/signal/volts", "t_s,ch0_v,ch1_v,ch2_v,ch3_v,ch4_v"),
        ("/unit/step", "t_unit_us,step_index,cycle_index,v1_state,c_state,v2_state"),
        ("/balance/reading", "t_s,mass_g,stable,raw_line"),
    ] {
        let csv = export(&[topic]);
        let mut lines = csv.lines();
        assert_eq!(lines.next(), Some(header), "{topic}");
        let rows: Vec<&str> = lines.collect();
        assert_eq!(rows.len() as u64, n[topic], "{topic}");
        let cols = header.split(',').count();
        for r in &rows {
            if topic != "/balance/reading" {
                assert_eq!(r.split(',').count(), cols, "{topic}: {r}");
            }
        }
    }
    // Uncalibrated samples have no Q: an empty cell, not "null" or NaN.
    let q = export(&["/signal/q_measured"]);
    assert!(q.lines().any(|l| l.ends_with(",,false")), "{}", &q[..200]);
    assert!(!q.contains("null") && !q.contains("NaN"));
}

#[test]
fn raw_batches_become_one_row_per_sample_time() {
    let rec = pumpbench_record::Recording::open(recording()).unwrap();
    let batches = rec.decode_topic::<pumpbench_record::RawBatch>().unwrap();
    let samples: usize = batches
        .iter()
        .map(|(_, b)| b.counts.len() / usize::from(b.channel_count))
        .sum();
    let csv = export(&["/unit/raw_batch"]);
    let mut lines = csv.lines();
    assert_eq!(
        lines.next(),
        Some("t_unit_us,sequence,ch0_counts,ch1_counts,ch2_counts,ch3_counts,ch4_counts")
    );
    let rows: Vec<Vec<u64>> = lines
        .map(|l| l.split(',').map(|c| c.parse().unwrap()).collect())
        .collect();
    assert_eq!(rows.len(), samples);
    let (_, b0) = &batches[0];
    assert_eq!(rows[0][0], b0.t0_us);
    assert_eq!(rows[1][0], b0.t0_us + u64::from(b0.dt_us));
    assert_eq!(
        rows[1][2..],
        b0.counts[5..10]
            .iter()
            .map(|&c| u64::from(c))
            .collect::<Vec<_>>()[..]
    );
}

#[test]
fn several_topics_share_one_file_with_a_topic_column() {
    let n = counts();
    let csv = export(&["/signal/q_measured", "/model/q"]);
    let mut lines = csv.lines();
    assert_eq!(
        lines.next(),
        Some("topic,t_s,q_ul_s,calibrated,q_out_ul_s,q_in_ul_s,q_v1_ul_s,q_c_ul_s,q_v2_ul_s")
    );
    let rows: Vec<&str> = lines.collect();
    assert_eq!(rows.len() as u64, n["/signal/q_measured"] + n["/model/q"]);
    assert!(rows
        .iter()
        .any(|r| r.starts_with("/model/q,") && r.split(',').nth(2) == Some("")));
}

#[test]
fn unknown_topics_existing_files_and_missing_recordings_are_refused() {
    let o = bin()
        .arg("export")
        .arg(recording())
        .args(["--topic", "/no/such", "--output", "-"])
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(1));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("/no/such") && err.contains("/signal/q_measured"),
        "{err}"
    );
    let dir = std::env::temp_dir().join(format!("pumpbench-export-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let out = dir.join("q.csv");
    std::fs::write(&out, "keep").unwrap();
    let o = bin()
        .arg("export")
        .arg(recording())
        .args(["--topic", "/signal/q_measured", "--output"])
        .arg(&out)
        .output()
        .unwrap();
    assert!(String::from_utf8_lossy(&o.stderr).contains("--overwrite"));
    assert_eq!(std::fs::read_to_string(&out).unwrap(), "keep");
    let o = bin()
        .arg("export")
        .arg(recording())
        .args(["--topic", "/signal/q_measured", "--overwrite", "--output"])
        .arg(&out)
        .output()
        .unwrap();
    assert!(o.status.success());
    assert!(std::fs::read_to_string(&out)
        .unwrap()
        .starts_with("t_s,q_ul_s,calibrated\n"));
    std::fs::remove_dir_all(&dir).unwrap();
    let o = bin()
        .args([
            "export",
            "/nonexistent.mcap",
            "--topic",
            "/model/q",
            "--output",
            "-",
        ])
        .output()
        .unwrap();
    assert!(String::from_utf8_lossy(&o.stderr).contains("no such file"));
}
