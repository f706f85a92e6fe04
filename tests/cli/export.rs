//! `pumpbench export`: any topic of a recording at its full rate as CSV, with the documented
//! header; raw batches one row per sample; several topics with a `topic` column; refusals.

use std::path::PathBuf;

use crate::harness::bin;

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
        ("/signal/q_measured", "t_run_s,t_s,q_ul_s,calibrated"),
        (
            "/model/q",
            "t_run_s,t_s,q_out_ul_s,q_in_ul_s,q_v1_ul_s,q_c_ul_s,q_v2_ul_s",
        ),
        ("/signal/delta_p", "t_run_s,t_s,p_a_pa,p_b_pa,delta_p_pa"),
        (
            "/lines/pressure",
            "t_run_s,t_s,measured_v1_kpa,measured_c_kpa,measured_v2_kpa,model_v1_kpa,model_c_kpa,model_v2_kpa",
        ),
        ("/signal/volts", "t_run_s,t_s,ch0_v,ch1_v,ch2_v,ch3_v,ch4_v"),
        (
            "/unit/step",
            "t_run_s,t_s,t_unit_us,step_index,cycle_index,v1_state,c_state,v2_state",
        ),
        ("/balance/reading", "t_run_s,t_s,mass_g,stable,raw_line"),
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
            // Every row has its run time, and where the message has a t_s it is that.
            let c: Vec<&str> = r.split(',').collect();
            let t_run: f64 = c[0].parse().unwrap_or_else(|_| panic!("{topic}: {r}"));
            if let Ok(t) = c[1].parse::<f64>() {
                assert_eq!(t_run, t, "{topic}: {r}");
            }
            // Run times to the nanosecond: no float noise such as 1.2089999999999999.
            for t in &c[..2] {
                let decimals = t.split('.').nth(1).map_or(0, str::len);
                assert!(decimals <= 9, "{topic}: {r}");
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
        Some("t_run_s,t_unit_us,sequence,ch0_counts,ch1_counts,ch2_counts,ch3_counts,ch4_counts")
    );
    let t_run: Vec<f64> = csv
        .lines()
        .skip(1)
        .map(|l| l.split(',').next().unwrap().parse().unwrap())
        .collect();
    let rows: Vec<Vec<u64>> = lines
        .map(|l| l.split(',').skip(1).map(|c| c.parse().unwrap()).collect())
        .collect();
    assert_eq!(rows.len(), samples);
    let (_, b0) = &batches[0];
    // Each sample's run time: the batch's t_s + k·dt.
    assert!(
        (t_run[0] - b0.t_s).abs() < 1e-9,
        "{} vs {}",
        t_run[0],
        b0.t_s
    );
    assert!((t_run[1] - b0.t_s - f64::from(b0.dt_us) * 1e-6).abs() < 1e-9);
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
        Some(
            "topic,t_run_s,t_s,q_ul_s,calibrated,q_out_ul_s,q_in_ul_s,q_v1_ul_s,q_c_ul_s,q_v2_ul_s"
        )
    );
    let rows: Vec<&str> = lines.collect();
    assert_eq!(rows.len() as u64, n["/signal/q_measured"] + n["/model/q"]);
    assert!(rows
        .iter()
        .any(|r| r.starts_with("/model/q,") && r.split(',').nth(3) == Some("")));
}

/// `/log` has no `t_s`: its run time is the log time less the run's start, so the zero
/// reading's line sits between `warm-up` and the end.
#[test]
fn log_lines_have_their_run_time() {
    let csv = export(&["/log"]);
    let mut lines = csv.lines();
    let header = lines.next().unwrap();
    assert!(header.starts_with("t_run_s,"), "{header}");
    let rows: Vec<(f64, &str)> = lines
        .map(|l| (l.split(',').next().unwrap().parse().unwrap(), l))
        .collect();
    assert!(rows.len() >= 3, "{csv}");
    for w in rows.windows(2) {
        assert!(w[0].0 <= w[1].0 + 1e-9, "in time order: {w:?}");
    }
    let ended = rows.iter().find(|r| r.1.contains("run ended")).unwrap();
    let summary = pumpbench_record::Recording::open(recording())
        .unwrap()
        .decode_topic::<pumpbench_record::RunSummary>()
        .unwrap();
    let duration = summary[0].1.duration_s;
    assert!(ended.0 >= duration - 1.0, "{} vs {duration}", ended.0);
}

/// `--format parquet`: the same rows and columns, typed; read back with the parquet crate.
#[test]
fn parquet_has_the_csv_rows_with_typed_columns() {
    use arrow_array::RecordBatchReader;
    use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
    let out = crate::harness::temp_in("export", "two.parquet");
    let o = bin()
        .arg("export")
        .arg(recording())
        .args([
            "--topic",
            "/signal/q_measured",
            "--topic",
            "/model/q",
            "--format",
            "parquet",
            "--overwrite",
            "--output",
        ])
        .arg(&out)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let reader = ParquetRecordBatchReaderBuilder::try_new(std::fs::File::open(&out).unwrap())
        .unwrap()
        .build()
        .unwrap();
    let schema = reader.schema();
    let names: Vec<String> = schema.fields().iter().map(|f| f.name().clone()).collect();
    let csv = export(&["/signal/q_measured", "/model/q"]);
    let csv_header: Vec<&str> = csv.lines().next().unwrap().split(',').collect();
    assert_eq!(names, csv_header);
    use arrow_schema::DataType;
    let ty = |n: &str| schema.field_with_name(n).unwrap().data_type().clone();
    assert_eq!(ty("topic"), DataType::Utf8);
    assert_eq!(ty("t_run_s"), DataType::Float64);
    assert_eq!(ty("calibrated"), DataType::Boolean, "not an object column");
    assert_eq!(ty("q_out_ul_s"), DataType::Float64);
    let mut rows = 0;
    let mut calibrated_nulls = 0;
    let mut first_t = None;
    for b in reader {
        let b = b.unwrap();
        rows += b.num_rows();
        calibrated_nulls += b.column_by_name("calibrated").unwrap().null_count();
        if first_t.is_none() {
            let t = b
                .column_by_name("t_run_s")
                .unwrap()
                .as_any()
                .downcast_ref::<arrow_array::Float64Array>()
                .unwrap()
                .value(0);
            first_t = Some(t);
        }
    }
    let n = counts();
    assert_eq!(rows as u64, n["/signal/q_measured"] + n["/model/q"]);
    // The /model/q rows have no `calibrated`: null, not false.
    assert_eq!(calibrated_nulls as u64, n["/model/q"]);
    let csv_first: f64 = csv
        .lines()
        .nth(1)
        .unwrap()
        .split(',')
        .nth(1)
        .unwrap()
        .parse()
        .unwrap();
    assert_eq!(first_t, Some(csv_first));
    std::fs::remove_file(&out).unwrap();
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
    let out = crate::harness::temp_in("export", "q.csv");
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
        .starts_with("t_run_s,t_s,q_ul_s,calibrated\n"));
    std::fs::remove_file(&out).unwrap();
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
