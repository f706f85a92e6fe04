//! Model throughput: simulated seconds per wall-clock second for the whole pump (three
//! membranes, 4 modes, 1 ms output), and the cost's scaling with simulated duration.
//!
//! Run with `cargo bench --bench model`. Prints medians over repeated runs; on a noisy
//! shared machine compare the ratios printed in the same run, not absolute times.
#![allow(clippy::disallowed_methods)] // waits on and measures the wall clock; unbounded test pipes

use pumpbench_model::{
    pump::{Drive, ModelOptions, Preset, Pump},
    sequence::Sequence,
    sim::{simulate, PumpModel, SimSettings},
};
use std::{hint::black_box, time::Instant};

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// Median wall time (s) and simulated time (s) of `simulate` for `cycles` evaluated cycles.
fn measure(
    pump: &Pump,
    drive: &Drive,
    opt: &ModelOptions,
    cycles: usize,
    runs: usize,
) -> (f64, f64) {
    let settings = SimSettings {
        cycles,
        settle_cycles: 0,
        dt_s: 1e-3,
    };
    let simulated = (cycles + 1) as f64 * drive.sequence.len() as f64 / drive.freq_hz; // + warm-up
    let mut times = Vec::with_capacity(runs);
    for _ in 0..runs {
        let t0 = Instant::now();
        let r = simulate(pump, drive, opt, &settings).expect("valid settings");
        black_box(r.q_av_m3_s);
        times.push(t0.elapsed().as_secs_f64());
    }
    (median(times), simulated)
}

/// The streaming model as the live service runs it: commands at the step edges, one
/// sample (all three membranes, ports) every 1 ms, nothing stored. Returns (wall s, simulated s).
fn measure_streaming(
    pump: &Pump,
    drive: &Drive,
    opt: &ModelOptions,
    cycles: usize,
    runs: usize,
) -> (f64, f64) {
    let n = drive.sequence.len();
    let steps = (cycles + 1) * n; // + warm-up
    let step_ms = (1000.0 / drive.freq_hz).round() as usize;
    let simulated = (steps * step_ms) as f64 * 1e-3;
    let mut times = Vec::with_capacity(runs);
    for _ in 0..runs {
        let mut model = PumpModel::new(pump, opt, drive.p0_pa, 1e-3).expect("valid");
        let t0 = Instant::now();
        let mut acc = 0.0;
        model.command(drive.sequence.warm_up_states());
        for k in 0..steps {
            if k >= n {
                model.command(drive.sequence.states(k - n));
            }
            for j in 1..=step_ms {
                model.advance_to(((k * step_ms + j) as f64) * 1e-3);
                acc += model.sample().q_out_m3_s;
            }
        }
        black_box(acc);
        times.push(t0.elapsed().as_secs_f64());
    }
    (median(times), simulated)
}

fn main() {
    let opt = ModelOptions::default();
    println!("streaming PumpModel (what `run` uses live): 3 membranes, {} modes, a sample every 1 ms, medians", opt.modes);
    for (preset, p0, f) in [(Preset::III, 50e3, 5.0), (Preset::I, 30e3, 3.0)] {
        let pump = Pump::preset(preset);
        let drive = Drive {
            p0_pa: p0,
            freq_hz: f,
            sequence: Sequence::default(),
        };
        let _ = measure_streaming(&pump, &drive, &opt, 2, 3);
        let (t10, s10) = measure_streaming(&pump, &drive, &opt, 10, 21);
        let (t100, s100) = measure_streaming(&pump, &drive, &opt, 100, 7);
        println!(
            "pump {:3} p0 = {:2} kPa f = {} Hz: 10 cycles ({s10:.1} s) {:.3} ms → {:.0}× real time; 100 cycles ({s100:.1} s) {:.2} ms → {:.0}× real time; cost ratio {:.2} for duration ratio {:.2}",
            preset.name(), p0 / 1e3, f, t10 * 1e3, s10 / t10, t100 * 1e3, s100 / t100, t100 / t10, s100 / s10
        );
    }
    let opt = ModelOptions::default();
    println!("`simulate` (the `model` command, stores every sample): 3 membranes, {} modes, 1 ms output, medians", opt.modes);
    for (preset, p0, f) in [(Preset::III, 50e3, 5.0), (Preset::I, 30e3, 3.0)] {
        let pump = Pump::preset(preset);
        let drive = Drive {
            p0_pa: p0,
            freq_hz: f,
            sequence: Sequence::default(),
        };
        let _ = measure(&pump, &drive, &opt, 2, 3); // warm caches
        let (t10, s10) = measure(&pump, &drive, &opt, 10, 21);
        let (t100, s100) = measure(&pump, &drive, &opt, 100, 7);
        println!(
            "pump {:3} p0 = {:2} kPa f = {} Hz: 10 cycles ({s10:.1} s simulated) {:.3} ms → {:.0}× real time; \
             100 cycles ({s100:.1} s) {:.2} ms → {:.0}× real time; cost ratio 100/10 cycles = {:.2} (duration ratio {:.2})",
            preset.name(),
            p0 / 1e3,
            f,
            t10 * 1e3,
            s10 / t10,
            t100 * 1e3,
            s100 / t100,
            t100 / t10,
            s100 / s10
        );
    }
}
