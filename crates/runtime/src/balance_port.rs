//! The thin async shell over a [`BalanceReader`]: any `AsyncRead + AsyncWrite` stream (a
//! serial port, a pseudo-terminal, `tokio::io::duplex`).
//!
//! Opening the RS-232 port is the link module's job (only `link/` knows tokio-serial):
//! parse `PORT[@BAUD]` with
//! `crate::link::serial::SerialSpec::parse_with_default(s, DEFAULT_BAUD_RATE)` and open it
//! with `crate::link::serial::open_port` (8N1, no flow control, as OHAUS ships), then
//! wrap the stream in a [`BalancePort`].

use pumpbench_bench::balance::{
    error::BalanceError,
    ohaus::{BalanceCounters, BalanceReader, OhausLine, OhausReading},
};
use std::{collections::VecDeque, time::Duration};
use tokio::{
    io::{AsyncRead, AsyncReadExt, AsyncWrite, AsyncWriteExt},
    time::Instant,
};

/// OHAUS factory default baud rate (9600 8N1, no handshake); pass it as the default of
/// `SerialSpec::parse_with_default`.
pub const DEFAULT_BAUD_RATE: u32 = 9600;

/// Commands the host sends (each terminated by CR LF).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum BalanceCommand {
    /// `IP`: immediate print of the displayed weight, stable or not.
    PrintOnce,
    /// `CP`: continuous print.
    ContinuousPrint,
    /// `0P`: stop automatic printing.
    StopPrinting,
    /// `T`: tare.
    Tare,
}

impl BalanceCommand {
    /// The bytes on the wire.
    pub fn as_bytes(self) -> &'static [u8] {
        match self {
            BalanceCommand::PrintOnce => b"IP\r\n",
            BalanceCommand::ContinuousPrint => b"CP\r\n",
            BalanceCommand::StopPrinting => b"0P\r\n",
            BalanceCommand::Tare => b"T\r\n",
        }
    }
}

/// A reading with the host time it arrived (read through `tokio::time`, so paused-clock
/// tests control it).
#[derive(Debug, Clone, PartialEq)]
pub struct TimedReading {
    /// When the line's terminator was read.
    pub received_at: Instant,
    /// The reading.
    pub reading: OhausReading,
    /// The line as the balance sent it (terminator stripped).
    pub raw_line: String,
}

/// A balance on a byte stream.
#[derive(Debug)]
pub struct BalancePort<S> {
    stream: S,
    reader: BalanceReader,
    queue: VecDeque<(Instant, OhausLine, String)>,
    buf: Box<[u8; 512]>,
}

impl<S: AsyncRead + AsyncWrite + Unpin> BalancePort<S> {
    /// Wraps a stream.
    pub fn new(stream: S) -> Self {
        BalancePort {
            stream,
            reader: BalanceReader::new(),
            queue: VecDeque::new(),
            buf: Box::new([0u8; 512]),
        }
    }

    /// Sends a command.
    pub async fn send(&mut self, command: BalanceCommand) -> Result<(), BalanceError> {
        let io = |source| BalanceError::Io {
            context: "sending a command",
            source,
        };
        self.stream
            .write_all(command.as_bytes())
            .await
            .map_err(io)?;
        self.stream.flush().await.map_err(io)
    }

    /// The next parsed line (reading or `ES`); malformed lines are counted and skipped.
    /// Cancel-safe: bytes already read stay buffered.
    pub async fn next_line(&mut self) -> Result<(Instant, OhausLine, String), BalanceError> {
        loop {
            if let Some(line) = self.queue.pop_front() {
                return Ok(line);
            }
            let n = match self.stream.read(&mut self.buf[..]).await {
                Ok(0) => return Err(BalanceError::Disconnected),
                Ok(n) => n,
                Err(e) if e.raw_os_error() == Some(5) => return Err(BalanceError::Disconnected),
                Err(source) => {
                    return Err(BalanceError::Io {
                        context: "reading",
                        source,
                    })
                }
            };
            let now = Instant::now();
            let bytes = &self.buf[..n];
            let mut feed = self.reader.feed(bytes);
            while let Some((line, raw)) = feed.next_with_raw() {
                self.queue.push_back((now, line, raw));
            }
        }
    }

    /// The next reading; an `ES` reply is [`BalanceError::ErrorReply`].
    pub async fn next_reading(&mut self) -> Result<TimedReading, BalanceError> {
        match self.next_line().await? {
            (received_at, OhausLine::Reading(reading), raw_line) => Ok(TimedReading {
                received_at,
                reading,
                raw_line,
            }),
            (_, OhausLine::ErrorReply, _) => Err(BalanceError::ErrorReply),
        }
    }

    /// Sends `IP` and waits up to `timeout` for the reading.
    pub async fn print_once(&mut self, timeout: Duration) -> Result<TimedReading, BalanceError> {
        self.send(BalanceCommand::PrintOnce).await?;
        tokio::time::timeout(timeout, self.next_reading())
            .await
            .map_err(|_| BalanceError::Timeout {
                waited_ms: timeout.as_millis() as u64,
            })?
    }

    /// Counters of the line reader.
    pub fn counters(&self) -> BalanceCounters {
        self.reader.counters()
    }

    /// The stream, e.g. to send a raw command.
    pub fn get_mut(&mut self) -> &mut S {
        &mut self.stream
    }

    /// The stream back.
    pub fn into_inner(self) -> S {
        self.stream
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[tokio::test]
    async fn reads_over_duplex_and_counts_malformed() {
        let (host, mut dev) = tokio::io::duplex(256);
        let mut port = BalancePort::new(host);
        dev.write_all(b"junk\r\n   1.2345 g ?\r\nES\r\n")
            .await
            .unwrap();
        let r = port.next_reading().await.unwrap();
        assert_eq!(r.reading.mantissa, 12345);
        assert!(!r.reading.stable);
        assert!(matches!(
            port.next_reading().await,
            Err(BalanceError::ErrorReply)
        ));
        let c = port.counters();
        assert_eq!(
            (c.lines, c.malformed, c.unstable, c.error_replies),
            (3, 1, 1, 1)
        );
        drop(dev);
        assert!(matches!(
            port.next_line().await,
            Err(BalanceError::Disconnected)
        ));
    }
}
