//! Sustained throughput of the serial link over a pseudo-terminal: the test
//! plays the unit, writing 5-channel `SampleBatch` messages as fast as the
//! pty takes them; the host side (opened by path, as a real port) decodes
//! them. Prints medians of 5 runs. A pty ignores the baud rate, so this
//! measures the software path (codec + tokio + tty layer), not a UART.
//!
//! ```text
//! cargo test --release --test link_throughput -- --ignored --nocapture
//! ```

use std::time::{Duration, Instant};

use firmware_protocol::{FrameBuf, HostMsg, SampleBatch, SampleCounts, UnitMicros, UnitMsg};
use pumpbench::link::serial::{open_serial, SerialSpec};
use pumpbench::link::{split_stream, MsgRx, MsgTx};
use tokio_serial::{SerialPort, SerialStream};

const CHANNELS: u32 = 5;
const RUNS: usize = 5;
const RUN_TIME: Duration = Duration::from_millis(1500);

fn batch(sequence: u32, samples_per_channel: u32) -> UnitMsg {
    let n = (CHANNELS * samples_per_channel) as u16;
    let counts: Vec<u16> = (0..n)
        .map(|i| (i.wrapping_mul(37) ^ sequence as u16) & 0x0FFF)
        .collect();
    UnitMsg::SampleBatch(SampleBatch {
        t_first_us: UnitMicros(u64::from(sequence) * 1000),
        sample_period_us: 100,
        sequence,
        channel_count: CHANNELS as u8,
        counts: SampleCounts::from_slice(&counts).expect("≤ 240 counts"),
    })
}

/// One run: returns (messages/s, per-channel samples/s, wire bytes/s).
async fn run(samples_per_channel: u32) -> (f64, f64, f64) {
    let (master, slave) = SerialStream::pair().expect("pty pair");
    let path = slave.name().expect("pty name");
    drop(slave);
    let (_htx, mut hrx) =
        open_serial::<HostMsg, UnitMsg>(&SerialSpec::new(path)).expect("open slave");
    let (mut dtx, _drx) = split_stream::<_, UnitMsg, HostMsg>(master);
    let frame_len = FrameBuf::encode(&batch(0, samples_per_channel))
        .expect("encode")
        .as_bytes()
        .len() as f64;
    let mut writer = tokio::spawn(async move {
        let mut seq = 0u32;
        let t0 = Instant::now();
        while t0.elapsed() < RUN_TIME {
            if dtx.send(&batch(seq, samples_per_channel)).await.is_err() {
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
                Ok(UnitMsg::SampleBatch(b)) => {
                    assert_eq!(b.sequence, received, "lost or reordered batch");
                    received += 1;
                }
                other => panic!("unexpected {other:?}"),
            },
            done = &mut writer => break done.expect("writer"),
        }
    };
    // drain what is still in flight
    while received < sent {
        match tokio::time::timeout(Duration::from_secs(2), hrx.recv()).await {
            Ok(Ok(_)) => received += 1,
            _ => break,
        }
    }
    let secs = t0.elapsed().as_secs_f64();
    let s = hrx.stats();
    assert_eq!((s.crc_errors, s.decode_errors), (0, 0));
    assert_eq!(received, sent);
    let msgs = f64::from(received) / secs;
    (
        msgs,
        msgs * f64::from(samples_per_channel),
        msgs * frame_len,
    )
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
#[ignore = "benchmark: run with --ignored --nocapture"]
async fn pty_throughput_5_channel_batches() {
    for spc in [20u32, 48] {
        let mut m = Vec::new();
        let mut s = Vec::new();
        let mut b = Vec::new();
        for _ in 0..RUNS {
            let (msgs, samples, bytes) = run(spc).await;
            m.push(msgs);
            s.push(samples);
            b.push(bytes);
        }
        let uart_921600 = 92_160.0 / (b[0] / m[0]);
        println!(
            "5 ch x {spc:>2} samples/batch over a pty: median {:>8.0} msg/s, {:>9.0} samples/s per channel \
             ({:>9.0} counts/s, {:>5.1} MB/s on the wire); a 921600-baud UART carries {:.0} msg/s",
            median(m),
            median(s.clone()),
            median(s) * f64::from(CHANNELS),
            median(b) / 1e6,
            uart_921600,
        );
    }
}
