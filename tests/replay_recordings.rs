//! Replays every recording in `recordings/`: the recomputed channels must match the
//! recorded ones, and the balance's Q_av must match the simulated pump's true Q_av
//! within the noise.

use pumpbench_analysis::replay::replay_file;
use pumpbench_model::{
    constants::M3_PER_UL,
    pump::{Drive, ModelOptions, Pump},
    sequence::Sequence,
    sim::{simulate, SimSettings},
};
use pumpbench_record::Recording;
use std::path::PathBuf;

fn recordings() -> Vec<PathBuf> {
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("recordings");
    let mut v: Vec<PathBuf> = std::fs::read_dir(&dir)
        .expect("recordings/ exists")
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|x| x == "mcap"))
        .collect();
    v.sort();
    v
}

/// Q_av of the recording's true pump by the model, µL/s.
fn truth_q_av_ul_s(path: &PathBuf) -> f64 {
    let meta = Recording::open(path).unwrap().metadata().unwrap();
    let rc = &meta["run_config"];
    let truth: Pump = serde_json::from_str(&rc["pump_truth"]).unwrap();
    let options: ModelOptions = serde_json::from_str(&rc["model_options"]).unwrap();
    let bits: Vec<[i64; 3]> = serde_json::from_str(&rc["sequence"]).unwrap();
    let drive = Drive {
        p0_pa: rc["p0_kpa"].parse::<f64>().unwrap() * 1e3,
        freq_hz: rc["freq_hz"].parse().unwrap(),
        sequence: Sequence::from_bits(&bits).unwrap(),
    };
    let r = simulate(
        &truth,
        &drive,
        &options,
        &SimSettings {
            cycles: 5,
            settle_cycles: 1,
            dt_s: 1e-3,
        },
    )
    .unwrap();
    r.q_av_m3_s / M3_PER_UL
}

#[test]
fn there_are_recordings() {
    assert!(recordings().len() >= 3, "{:?}", recordings());
}

/// A committed recording written by an older format version must be regenerated (the
/// commands are in `recordings/README.md`).
#[test]
fn every_recording_is_of_the_current_format() {
    for path in recordings() {
        let meta = Recording::open(&path).unwrap().metadata().unwrap();
        let format = meta
            .get("versions")
            .and_then(|v| v.get("recording_format"))
            .map(String::as_str)
            .unwrap_or("1 (no recording_format)");
        assert_eq!(
            format,
            pumpbench_record::RECORDING_FORMAT.to_string(),
            "{} was written by an older pumpbench: regenerate it (recordings/README.md)",
            path.display()
        );
        assert!(
            meta["run_config"].contains_key("start_time_utc"),
            "{}",
            path.display()
        );
    }
}

#[test]
fn replay_reproduces_every_recording() {
    for path in recordings() {
        let (report, q, model) = replay_file(&path, None).unwrap();
        let s = &report.summary;
        eprintln!("{}: {:?}", path.display(), report);
        assert!(s.cycles >= 5, "{}: {} cycles", path.display(), s.cycles);
        assert!(!q.is_empty() && q.len() == model.len());
        assert!(
            !report
                .recomputed_max_abs_diff
                .contains_key("message_count_mismatch"),
            "{}",
            path.display()
        );
        for (k, v) in &report.recomputed_max_abs_diff {
            assert!(*v < 1e-9, "{}: {k} differs by {v}", path.display());
        }
        assert!(
            report.compared.values().all(|&n| n > 100),
            "{:?}",
            report.compared
        );
        // The balance's Q_av against the true pump's, within 3 standard errors.
        let truth = truth_q_av_ul_s(&path);
        let (qb, se) = (
            s.q_av_balance_ul_s.unwrap(),
            s.q_av_balance_stderr_ul_s.unwrap(),
        );
        eprintln!("  Q_av balance {qb:.4} ± {se:.4}, truth {truth:.4} µL/s");
        assert!(
            (qb - truth).abs() < 3.0 * se + 0.01 * truth,
            "{}: {qb} ± {se} vs {truth}",
            path.display()
        );
        // Calibrated Q_av equals the balance's within its standard error when nothing was
        // lost (lost batches bias the mean ΔP of the cycles they fall in).
        if s.dropped == 0 {
            assert!(
                (s.q_av_measured_ul_s.unwrap() - qb).abs() < se,
                "{}",
                path.display()
            );
        }
    }
}

#[test]
fn the_fault_recording_counts_its_losses() {
    let path = recordings()
        .into_iter()
        .find(|p| p.to_string_lossy().contains("faults"))
        .expect("a fault recording");
    let (report, _, _) = replay_file(&path, None).unwrap();
    assert!(report.summary.crc_errors > 0, "{:?}", report.summary);
    assert!(report.summary.dropped > 0, "{:?}", report.summary);
}
