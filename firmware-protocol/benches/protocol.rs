//! Encode + decode throughput of sample batches on serial and CAN, and the
//! link figures they imply.
//!
//! `cargo bench -p firmware-protocol --bench protocol`

use criterion::{black_box, criterion_group, criterion_main, Criterion, Throughput};
use firmware_protocol::{
    can::{encode_unit, Reassembler},
    capacity, *,
};

const CHANNELS: u8 = 5;

fn batch(samples: usize) -> UnitMsg {
    let mut counts = SampleCounts::new();
    for i in 0..samples * usize::from(CHANNELS) {
        counts.push(((i * 37 + 2048) % 4096) as u16).unwrap();
    }
    UnitMsg::SampleBatch(SampleBatch {
        t_first_us: UnitMicros(3_600_000_000),
        sample_period_us: 1_000,
        sequence: 123_456,
        channel_count: CHANNELS,
        counts,
    })
}

fn print_figures() {
    for samples in [20u16, 48] {
        let msg = batch(usize::from(samples));
        let wire = FrameBuf::encode(&msg).unwrap().as_bytes().len();
        let sample_bytes = usize::from(samples) * usize::from(CHANNELS) * 2;
        let can_frames = encode_unit(&msg).unwrap().as_slice().len();
        println!(
            "figures: {CHANNELS} ch × {samples}: serial {wire} B/frame, efficiency {:.1} %; \
             CAN {can_frames} frames; max rate (100 % link) serial@921600 {} Hz, CAN@1M {} Hz; \
             (80 %) serial {} Hz, CAN {} Hz",
            100.0 * sample_bytes as f64 / wire as f64,
            capacity::serial_max_sample_rate_hz(CHANNELS, samples, 921_600, 1.0),
            capacity::can_max_sample_rate_hz(CHANNELS, samples, 1_000_000, 1.0),
            capacity::serial_max_sample_rate_hz(CHANNELS, samples, 921_600, 0.8),
            capacity::can_max_sample_rate_hz(CHANNELS, samples, 1_000_000, 0.8),
        );
    }
}

fn serial(c: &mut Criterion) {
    print_figures();
    let mut group = c.benchmark_group("serial");
    for samples in [20usize, 48] {
        let msg = batch(samples);
        group.throughput(Throughput::Elements(1));
        group.bench_function(format!("encode+decode 5ch x {samples}"), |b| {
            let mut decoder = UnitMsgDecoder::new();
            let mut buf = [0u8; MAX_FRAME_SIZE];
            b.iter(|| {
                let frame = encode_frame(black_box(&msg), &mut buf).unwrap();
                match decoder.feed(frame) {
                    Feed::Message { msg, .. } => black_box(msg),
                    other => panic!("{other:?}"),
                };
            })
        });
        let frame = FrameBuf::encode(&msg).unwrap();
        group.bench_function(format!("decode 5ch x {samples}"), |b| {
            let mut decoder = UnitMsgDecoder::new();
            b.iter(|| match decoder.feed(black_box(frame.as_bytes())) {
                Feed::Message { msg, .. } => black_box(msg),
                other => panic!("{other:?}"),
            })
        });
    }
    group.finish();
}

fn can(c: &mut Criterion) {
    let mut group = c.benchmark_group("can");
    for samples in [20usize, 48] {
        let msg = batch(samples);
        group.throughput(Throughput::Elements(1));
        group.bench_function(format!("encode+reassemble 5ch x {samples}"), |b| {
            let mut rx = Reassembler::<UnitMsg>::for_host();
            b.iter(|| {
                let frames = encode_unit(black_box(&msg)).unwrap();
                let mut last = None;
                for f in &frames {
                    last = rx.push(f).unwrap();
                }
                black_box(last.unwrap());
            })
        });
    }
    group.finish();
}

criterion_group!(benches, serial, can);
criterion_main!(benches);
