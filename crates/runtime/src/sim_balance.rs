//! The simulated balance served over a byte stream (a pseudo-terminal master,
//! `tokio::io::duplex`), timed by `tokio::time`.
use std::time::Duration;

use pumpbench_bench::balance::{BalanceError, SimulatedBalance};
use tokio::{
    io::{AsyncRead, AsyncReadExt, AsyncWrite, AsyncWriteExt},
    sync::mpsc,
};

fn is_hang_up(e: &std::io::Error) -> bool {
    use std::io::ErrorKind as K;
    // A pty master reads EIO once the slave side is closed.
    matches!(
        e.kind(),
        K::BrokenPipe | K::ConnectionReset | K::UnexpectedEof
    ) || e.raw_os_error() == Some(5)
}

/// Serves `balance` over `stream` until the peer hangs up: host commands are answered,
/// continuous prints go out every print interval (timed by `tokio::time`), and every
/// volume increment (m³) received on `volume_m3` is added to the mass. When the volume
/// sender is dropped the mass stays constant. Returns the balance at the end.
pub async fn serve_simulated_balance<S>(
    mut balance: SimulatedBalance,
    stream: S,
    mut volume_m3: mpsc::Receiver<f64>,
) -> Result<SimulatedBalance, BalanceError>
where
    S: AsyncRead + AsyncWrite,
{
    let (mut rx, mut tx) = tokio::io::split(stream);
    let interval_s = balance.settings().print_interval_s;
    let mut tick = tokio::time::interval(Duration::from_secs_f64(interval_s));
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    let mut buf = [0u8; 256];
    let mut out = Vec::with_capacity(256);
    let mut volume_open = true;
    loop {
        tokio::select! {
            biased;
            read = rx.read(&mut buf) => match read {
                Ok(0) => return Ok(balance),
                Ok(n) => balance.on_bytes(&buf[..n], &mut out),
                Err(e) if is_hang_up(&e) => return Ok(balance),
                Err(source) => return Err(BalanceError::Io { context: "reading commands", source }),
            },
            dv = volume_m3.recv(), if volume_open => match dv {
                Some(dv) => balance.add_volume_m3(dv),
                None => volume_open = false,
            },
            _ = tick.tick() => balance.advance(interval_s, &mut out),
        }
        if !out.is_empty() {
            let written = async {
                tx.write_all(&out).await?;
                tx.flush().await
            }
            .await;
            match written {
                Ok(()) => out.clear(),
                Err(e) if is_hang_up(&e) => return Ok(balance),
                Err(source) => {
                    return Err(BalanceError::Io {
                        context: "printing",
                        source,
                    })
                }
            }
        }
    }
}
