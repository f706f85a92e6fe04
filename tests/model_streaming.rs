//! The streaming simulation (what `model --json` and `--csv` use without `--plot`) gives
//! the same samples and summary as the stored one, without keeping the samples.

use pumpbench_model::{
    pump::{Drive, ModelOptions, Preset, Pump},
    sequence::Sequence,
    sim::{simulate, simulate_streaming, SimSettings},
};

#[test]
fn streamed_samples_and_figures_equal_the_stored_ones() {
    let pump = Pump::preset(Preset::III);
    let drive = Drive {
        p0_pa: 50e3,
        freq_hz: 5.0,
        sequence: Sequence::default(),
    };
    let settings = SimSettings {
        cycles: 3,
        settle_cycles: 1,
        dt_s: 1e-3,
    };
    let opt = ModelOptions::default();
    let stored = simulate(&pump, &drive, &opt, &settings).unwrap();
    let mut streamed = Vec::new();
    let r = simulate_streaming(&pump, &drive, &opt, &settings, |s| {
        streamed.push(s.q_out_m3_s)
    })
    .unwrap();
    assert!(r.samples.is_empty());
    assert_eq!(streamed.len(), stored.samples.len());
    assert!(streamed
        .iter()
        .zip(&stored.samples)
        .all(|(a, b)| *a == b.q_out_m3_s));
    assert_eq!(r.q_av_m3_s, stored.q_av_m3_s);
    assert_eq!(r.stroke_m3, stored.stroke_m3);
    let peak = stored
        .samples
        .iter()
        .map(|s| s.q_out_m3_s)
        .fold(f64::NEG_INFINITY, f64::max);
    let min = stored
        .samples
        .iter()
        .map(|s| s.q_out_m3_s)
        .fold(f64::INFINITY, f64::min);
    assert_eq!((r.q_out_peak_m3_s, r.q_out_min_m3_s), (peak, min));
    assert!(peak > 0.0 && min < peak);
}
