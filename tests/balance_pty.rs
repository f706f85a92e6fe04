//! The simulated balance on a real pseudo-terminal (`SerialStream::pair()`): the balance
//! serves the master, the host opens the slave by its path like a serial port.

use pumpbench_bench::balance::{BalanceError, SimBalanceSettings, SimulatedBalance};
use pumpbench_runtime::{
    balance_port::{BalanceCommand, BalancePort, DEFAULT_BAUD_RATE},
    link::serial::{open_port, SerialSpec},
    sim_balance::serve_simulated_balance,
};
use std::time::Duration;
use tokio::sync::mpsc;
use tokio_serial::{SerialPort, SerialStream};

const PRINT_INTERVAL_S: f64 = 0.02;
const WAIT: Duration = Duration::from_secs(5);

fn balance() -> SimulatedBalance {
    SimulatedBalance::new(SimBalanceSettings {
        print_interval_s: PRINT_INTERVAL_S,
        noise_sd_kg: 0.0,
        ..SimBalanceSettings::default()
    })
    .unwrap()
}

/// A pty pair with the balance served on the master; returns the host's port on the
/// slave (opened by path) and the volume sender.
fn setup() -> (BalancePort<SerialStream>, mpsc::Sender<f64>, SerialStream) {
    let (master, slave) = SerialStream::pair().expect("pty pair");
    let path = slave.name().expect("slave has a path");
    // PORT without @BAUD: the balance's 9600 Bd default applies.
    let spec = SerialSpec::parse_with_default(&path, DEFAULT_BAUD_RATE).unwrap();
    assert_eq!(spec.baud, 9600);
    let host = open_port(&spec).expect("open the slave by path");
    let (volume_tx, volume_rx) = mpsc::channel(16);
    tokio::spawn(serve_simulated_balance(balance(), master, volume_rx));
    // Keep the pair's own slave handle open for the test's duration.
    (BalancePort::new(host), volume_tx, slave)
}

#[tokio::test]
async fn continuous_print_over_a_pty() {
    let (mut port, volume, _slave) = setup();
    port.send(BalanceCommand::ContinuousPrint).await.unwrap();
    let mut readings = Vec::new();
    for i in 0..10 {
        if i == 3 {
            volume.send(2e-6).await.unwrap(); // 2 mL → 1.9964 g
        }
        let r = tokio::time::timeout(WAIT, port.next_reading())
            .await
            .unwrap()
            .unwrap();
        readings.push(r);
    }
    let c = port.counters();
    assert_eq!((c.malformed, c.error_replies), (0, 0));
    assert!(c.readings >= 10);
    assert_eq!(readings[0].reading.mass_kg(), 0.0);
    let last = readings.last().unwrap().reading;
    assert!((last.mass_kg() - 1.9964e-3).abs() < 1e-10, "{last:?}");
    // Readings arrive about one print interval apart.
    let span = readings[9].received_at - readings[1].received_at;
    assert!(
        span >= Duration::from_secs_f64(8.0 * PRINT_INTERVAL_S * 0.5),
        "{span:?}"
    );
    port.send(BalanceCommand::StopPrinting).await.unwrap();
}

#[tokio::test]
async fn print_once_gives_one_reading() {
    let (mut port, volume, _slave) = setup();
    volume.send(1e-6).await.unwrap();
    tokio::time::sleep(Duration::from_millis(50)).await;
    let r = port.print_once(WAIT).await.unwrap();
    assert!((r.reading.mass_kg() - 0.9982e-3).abs() < 1e-10, "{r:?}");
    assert!(r.reading.stable);
    // No further line for many print intervals.
    let more = tokio::time::timeout(Duration::from_millis(300), port.next_line()).await;
    assert!(more.is_err(), "unexpected line {more:?}");
    assert_eq!(port.counters().lines, 1);
}

#[tokio::test]
async fn unknown_command_gets_es() {
    let (master, slave) = SerialStream::pair().unwrap();
    let (_volume_tx, volume_rx) = mpsc::channel(1);
    tokio::spawn(serve_simulated_balance(balance(), master, volume_rx));
    let mut port = BalancePort::new(slave);
    tokio::io::AsyncWriteExt::write_all(port_stream(&mut port), b"XX\r\n")
        .await
        .unwrap();
    let got = tokio::time::timeout(WAIT, port.next_reading())
        .await
        .unwrap();
    assert!(matches!(got, Err(BalanceError::ErrorReply)));
    assert_eq!(port.counters().error_replies, 1);
}

fn port_stream(port: &mut BalancePort<SerialStream>) -> &mut SerialStream {
    port.get_mut()
}

#[tokio::test]
async fn duplex_works_too() {
    let (host, dev) = tokio::io::duplex(1024);
    let (_volume_tx, volume_rx) = mpsc::channel(1);
    let server = tokio::spawn(serve_simulated_balance(balance(), dev, volume_rx));
    let mut port = BalancePort::new(host);
    let r = port.print_once(WAIT).await.unwrap();
    assert_eq!(r.reading.mantissa, 0);
    drop(port);
    let balance = server.await.unwrap().unwrap();
    assert_eq!(balance.lines_printed(), 1);
}
