//! The sensor chain: counts → volts → Pa round trips within half an LSB, ΔP, batches,
//! and the zero reading.

use firmware_protocol::{ChannelMask, SampleBatch, SampleCounts, UnitMicros};
use proptest::prelude::*;
use pumpbench_bench::sensor::{
    Adc, PressureSensor, CHANNELS, CH_LINES, CH_SENSOR_A, CH_SENSOR_B, PA_PER_PSI,
};
use pumpbench_host_core::signal::{
    ChannelLayout, SensorChain, SensorChainSettings, SignalError, ZeroReading, ZeroSettings,
};
use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64;

/// Slack for floating-point rounding on top of the ½ LSB bound, Pa.
const FP_SLACK_PA: f64 = 1e-9;

fn chain_all() -> SensorChain {
    SensorChain::new(SensorChainSettings::default(), ChannelLayout::all()).unwrap()
}

/// Counts a sensor produces at gauge pressure `p_pa` (the forward direction).
fn counts(adc: &Adc, sensor: &PressureSensor, p_pa: f64) -> u16 {
    adc.counts_from_volts(sensor.volts_from_pa(p_pa))
}

proptest! {
    #[test]
    fn round_trip_is_within_half_an_lsb(
        p_a in 0.0..PA_PER_PSI,
        p_b in 0.0..PA_PER_PSI,
        lines in proptest::array::uniform3(-100e3..100e3f64),
    ) {
        let chain = chain_all();
        let s = *chain.settings();
        let raw = [
            counts(&s.adc, &s.sensor_a, p_a),
            counts(&s.adc, &s.sensor_b, p_b),
            counts(&s.adc, &s.lines[0], lines[0]),
            counts(&s.adc, &s.lines[1], lines[1]),
            counts(&s.adc, &s.lines[2], lines[2]),
        ];
        let out = chain.convert(&raw).unwrap();
        let half_a = chain.half_lsb_pa(CH_SENSOR_A).unwrap();
        let half_b = chain.half_lsb_pa(CH_SENSOR_B).unwrap();
        prop_assert!((out.p_a_pa - p_a).abs() <= half_a + FP_SLACK_PA);
        prop_assert!((out.p_b_pa - p_b).abs() <= half_b + FP_SLACK_PA);
        prop_assert!((out.dp_pa - (p_a - p_b)).abs() <= half_a + half_b + FP_SLACK_PA);
        prop_assert_eq!(out.dp_pa, out.p_a_pa - out.p_b_pa);
        for (i, &p) in lines.iter().enumerate() {
            let half = chain.half_lsb_pa(CH_LINES[i]).unwrap();
            let got = out.line_pa[i].unwrap();
            prop_assert!((got - p).abs() <= half + FP_SLACK_PA, "line {}: {} vs {}", i, got, p);
        }
    }
}

#[test]
fn half_lsb_figures() {
    let chain = chain_all();
    // 12 bits over 5 V, 4 V span over 1 psi: ½ · 5/4095 · 6894.757/4 = 1.0523 Pa.
    let half = chain.half_lsb_pa(CH_SENSOR_A).unwrap();
    assert!((half - 0.5 * 5.0 / 4095.0 * PA_PER_PSI / 4.0).abs() < 1e-12);
    assert!((half - 1.0523).abs() < 1e-4);
    assert_eq!(chain.half_lsb_pa(CHANNELS), None);
}

#[test]
fn sensors_only_layout_has_no_lines() {
    let layout = ChannelLayout::from_mask(ChannelMask::SENSORS).unwrap();
    let chain = SensorChain::new(SensorChainSettings::default(), layout).unwrap();
    let out = chain.convert(&[2048, 410]).unwrap();
    assert_eq!(out.line_pa, [None, None, None]);
    assert!(out.dp_pa > 0.0);
}

#[test]
fn batch_samples_carry_their_times() {
    let layout = ChannelLayout::from_mask(ChannelMask::SENSORS).unwrap();
    let chain = SensorChain::new(SensorChainSettings::default(), layout).unwrap();
    let s = *chain.settings();
    let mut raw = Vec::new();
    for i in 0..4 {
        raw.push(counts(&s.adc, &s.sensor_a, 1000.0 + 100.0 * i as f64));
        raw.push(counts(&s.adc, &s.sensor_b, 500.0));
    }
    let batch = SampleBatch {
        t_first_us: UnitMicros(1_000_000),
        sample_period_us: 500,
        sequence: 7,
        channel_count: 2,
        counts: SampleCounts::from_slice(&raw).unwrap(),
    };
    let got: Vec<_> = chain
        .convert_batch(&batch)
        .collect::<Result<_, _>>()
        .unwrap();
    assert_eq!(got.len(), 4);
    for (i, (t, p)) in got.iter().enumerate() {
        assert_eq!(t.as_us(), 1_000_000 + 500 * i as u64);
        assert!((p.dp_pa - (500.0 + 100.0 * i as f64)).abs() <= 2.0 * 1.06);
    }
    let bad = SampleBatch {
        channel_count: 1,
        ..batch
    };
    assert!(matches!(
        chain.convert_batch(&bad).next(),
        Some(Err(SignalError::WrongChannelCount {
            expected: 2,
            got: 1
        }))
    ));
}

/// The real sensors have offsets off the datasheet's 0.5 V, and the water columns put a
/// hydrostatic head on each; the zero reading taken vented at rest removes both.
#[test]
fn zero_reading_removes_offsets_and_heads() {
    let adc = Adc::default();
    let mut true_a = PressureSensor::honeywell_40pc001b(5.0);
    true_a.offset_v = 0.523; // +23 mV offset error ≈ +40 Pa
    let mut true_b = PressureSensor::honeywell_40pc001b(5.0);
    true_b.offset_v = 0.481;
    let mut true_line = PressureSensor::line_transducer(5.0);
    true_line.offset_v = 2.512;
    let (head_a_pa, head_b_pa) = (147.0, 88.0); // ≈ 15 mm and 9 mm of water
    let mut rng = Pcg64::seed_from_u64(11);
    // Analogue noise of ~1 LSB dithers the quantiser, so the mean resolves sub-LSB.
    let lsb_v = adc.vref_v / f64::from(adc.max_count());
    let noisy =
        |v: f64, rng: &mut Pcg64| adc.counts_from_volts(v + lsb_v * rng.gen_range(-1.5..1.5));
    let sample = |p_a: f64, p_b: f64, p_line: f64, rng: &mut Pcg64| {
        [
            noisy(true_a.volts_from_pa(p_a), rng),
            noisy(true_b.volts_from_pa(p_b), rng),
            noisy(true_line.volts_from_pa(p_line), rng),
            noisy(true_line.volts_from_pa(p_line), rng),
            noisy(true_line.volts_from_pa(p_line), rng),
        ]
    };

    let layout = ChannelLayout::all();
    let mut chain = SensorChain::new(SensorChainSettings::default(), layout).unwrap();
    let mut zero = ZeroReading::new(layout, &adc);
    for _ in 0..4000 {
        zero.push(&sample(head_a_pa, head_b_pa, 0.0, &mut rng))
            .unwrap();
    }
    // Before the zero, the datasheet offsets are far off.
    let rest = chain
        .convert(&sample(head_a_pa, head_b_pa, 0.0, &mut rng))
        .unwrap();
    assert!(rest.p_a_pa > 150.0 && rest.dp_pa.abs() > 100.0, "{rest:?}");

    chain.apply_zero(&zero, &ZeroSettings::default()).unwrap();
    // Averaged over many noiseless-quantised conversions the error is the zero's own
    // error (≪ 1 LSB) plus quantisation; one conversion is within ½ LSB + that.
    let half_a = chain.half_lsb_pa(CH_SENSOR_A).unwrap();
    let half_line = chain.half_lsb_pa(CH_LINES[0]).unwrap();
    let exact = |v: f64| adc.counts_from_volts(v);
    let run = [
        exact(true_a.volts_from_pa(head_a_pa + 500.0)),
        exact(true_b.volts_from_pa(head_b_pa + 200.0)),
        exact(true_line.volts_from_pa(30e3)),
        exact(true_line.volts_from_pa(-30e3)),
        exact(true_line.volts_from_pa(0.0)),
    ];
    let out = chain.convert(&run).unwrap();
    let tol_zero_a = 0.2 * 2.0 * half_a; // zero estimate within 0.2 LSB
    assert!((out.p_a_pa - 500.0).abs() <= half_a + tol_zero_a, "{out:?}");
    assert!((out.p_b_pa - 200.0).abs() <= half_a + tol_zero_a, "{out:?}");
    assert!(
        (out.dp_pa - 300.0).abs() <= 2.0 * (half_a + tol_zero_a),
        "{out:?}"
    );
    let tol_zero_line = 0.2 * 2.0 * half_line;
    assert!((out.line_pa[0].unwrap() - 30e3).abs() <= half_line + tol_zero_line);
    assert!((out.line_pa[1].unwrap() + 30e3).abs() <= half_line + tol_zero_line);
    assert!(out.line_pa[2].unwrap().abs() <= half_line + tol_zero_line);
    // The span is kept, only the offset moved.
    assert_eq!(chain.settings().sensor_a.span_v, true_a.span_v);
    assert!(
        (chain.settings().sensor_a.offset_v - true_a.volts_from_pa(head_a_pa)).abs() < 0.2 * lsb_v
    );
}

#[test]
fn bad_zero_windows_are_refused_and_change_nothing() {
    let adc = Adc::default();
    let layout = ChannelLayout::from_mask(ChannelMask::SENSORS).unwrap();
    let mut chain = SensorChain::new(SensorChainSettings::default(), layout).unwrap();
    let before = *chain.settings();
    let settings = ZeroSettings::default();

    let mut short = ZeroReading::new(layout, &adc);
    short.push(&[410, 410]).unwrap();
    assert_eq!(
        chain.apply_zero(&short, &settings),
        Err(SignalError::ZeroTooShort {
            samples: 1,
            min_samples: 16
        })
    );

    let mut clipped = ZeroReading::new(layout, &adc);
    for i in 0..20 {
        clipped
            .push(&[410, if i == 3 { 4095 } else { 410 }])
            .unwrap();
    }
    assert_eq!(
        chain.apply_zero(&clipped, &settings),
        Err(SignalError::ZeroSaturated {
            channel: 1,
            saturated: 1
        })
    );

    let mut noisy = ZeroReading::new(layout, &adc);
    for i in 0..20 {
        noisy
            .push(&[if i % 2 == 0 { 300 } else { 500 }, 410])
            .unwrap();
    }
    assert!(matches!(
        chain.apply_zero(&noisy, &settings),
        Err(SignalError::ZeroNoisy { channel: 0, .. })
    ));
    assert_eq!(*chain.settings(), before);
    assert_eq!(
        noisy.push(&[1]),
        Err(SignalError::WrongChannelCount {
            expected: 2,
            got: 1
        })
    );
}
