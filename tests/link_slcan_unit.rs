//! The simulated unit over slcan: the host opens a pseudo-terminal as an slcan adapter
//! (`--can slcan:PORT`), the test plays the adapter with the unit on its bus. Hello,
//! configure, start, sample batches and step events on the schedule, stop.

use firmware_protocol::{
    can::CanFrame, ChannelMask, CommandKind, HostMsg, StartTime, UnitConfig, UnitMsg,
};
use pumpbench_model::pump::{Preset, Pump};
use pumpbench_runtime::{
    link::{
        can::{
            open_can,
            slcan::{encode_line, SlcanEvent, SlcanRx},
            CanFrameRx, CanFrameTx, CanMsgRx, CanMsgTx, CanRxStats, CanSpec,
        },
        serial::SerialSpec,
        LinkError, LinkErrorKind, MsgRx, MsgTx,
    },
    unit_task::run_unit,
};
use pumpbench_unit::{SimUnit, UnitSettings};
use std::{sync::Arc, time::Duration};
use tokio::{
    io::{AsyncWriteExt, ReadHalf, WriteHalf},
    sync::Mutex,
    time::timeout,
};
use tokio_serial::{SerialPort, SerialStream};
use tokio_util::sync::CancellationToken;

type Writer = Arc<Mutex<WriteHalf<SerialStream>>>;

/// The adapter's bus side seen by the unit: frames the host transmitted; every command
/// line is acknowledged with `\r`, every transmitted frame with `z\r`.
struct AdapterRx {
    rx: SlcanRx<ReadHalf<SerialStream>>,
    writer: Writer,
    /// Command lines (C, S8, O) answered: adapter commands, not malformed bus traffic.
    commands: u64,
}

impl CanFrameRx for AdapterRx {
    async fn recv_frame(&mut self) -> Result<CanFrame, LinkError> {
        loop {
            let ev = self.rx.next_event().await?;
            let answer: &[u8] = if matches!(ev, SlcanEvent::Frame(_)) {
                b"z\r"
            } else {
                b"\r"
            };
            if matches!(ev, SlcanEvent::Malformed(_)) {
                self.commands += 1;
            }
            self.writer
                .lock()
                .await
                .write_all(answer)
                .await
                .map_err(|e| LinkError::new(LinkErrorKind::Disconnected, e))?;
            if let SlcanEvent::Frame(f) = ev {
                return Ok(f);
            }
        }
    }

    fn rx_stats(&self) -> CanRxStats {
        let mut s = self.rx.rx_stats();
        s.malformed = s.malformed.saturating_sub(self.commands);
        s
    }
}

/// Frames the unit puts on the bus, as the adapter reports them to the host.
struct AdapterTx {
    writer: Writer,
}

impl CanFrameTx for AdapterTx {
    async fn send_frame(&mut self, frame: &CanFrame) -> Result<(), LinkError> {
        self.writer
            .lock()
            .await
            .write_all(encode_line(frame).as_bytes())
            .await
            .map_err(|e| LinkError::new(LinkErrorKind::Disconnected, e))
    }
}

async fn next_msg(rx: &mut impl MsgRx<UnitMsg>, what: &str) -> UnitMsg {
    timeout(Duration::from_secs(10), rx.recv())
        .await
        .unwrap_or_else(|_| panic!("timeout waiting for {what}"))
        .expect(what)
}

#[tokio::test]
async fn simulated_unit_serves_a_host_over_slcan() {
    let (master, slave) = SerialStream::pair().expect("pty pair");
    let path = slave.name().expect("slave path");
    let (r, w) = tokio::io::split(master);
    let writer: Writer = Arc::new(Mutex::new(w));
    let unit_rx: CanMsgRx<AdapterRx, HostMsg> = CanMsgRx::new(AdapterRx {
        rx: SlcanRx::new(r),
        writer: writer.clone(),
        commands: 0,
    });
    let unit_tx: CanMsgTx<AdapterTx, UnitMsg> = CanMsgTx::new(AdapterTx { writer });
    let unit = SimUnit::new(UnitSettings::new(Pump::preset(Preset::I))).expect("unit");
    let cancel = CancellationToken::new();
    let unit_task = run_unit(unit, unit_tx, unit_rx, cancel.clone());
    let host = async {
        let spec = CanSpec::Slcan(SerialSpec::new(path.clone()));
        let (mut htx, mut hrx) = open_can::<HostMsg, UnitMsg>(&spec)
            .await
            .expect("slcan handshake");
        htx.send(&HostMsg::Hello {
            protocol_version: firmware_protocol::PROTOCOL_VERSION,
        })
        .await
        .unwrap();
        loop {
            match next_msg(&mut hrx, "hello reply").await {
                UnitMsg::HelloReply { .. } => break,
                UnitMsg::Fault { code, .. } => panic!("fault {code:?}"),
                other => eprintln!("before the hello reply: {other:?}"),
            }
        }
        // The paper's six steps, as the host sends them.
        let sequence =
            pumpbench_host_core::table::unit_table(&pumpbench_model::sequence::Sequence::default())
                .unwrap();
        let cfg = UnitConfig {
            p0_pa: [30_000; 3],
            pressure_limit_pa: 60_000,
            sample_rate_hz: 200,
            channel_mask: ChannelMask::ALL,
            samples_per_batch: 20,
            sequence,
            step_period_us: 50_000,
            heartbeat_timeout_ms: 2_000,
        };
        htx.send(&HostMsg::Configure(cfg)).await.unwrap();
        loop {
            match next_msg(&mut hrx, "configure ack").await {
                UnitMsg::Ack {
                    command: CommandKind::Configure,
                } => break,
                UnitMsg::Nack { reason, .. } => panic!("configure refused: {reason:?}"),
                _ => {}
            }
        }
        htx.send(&HostMsg::Start {
            start: StartTime::Now,
        })
        .await
        .unwrap();
        let (mut edges, mut batches) = (Vec::new(), Vec::new());
        while edges.len() < 8 {
            match next_msg(&mut hrx, "batches and step events").await {
                UnitMsg::StepEvent {
                    t_edge_us,
                    step_index,
                    ..
                } if step_index < 6 => edges.push(t_edge_us.0),
                UnitMsg::SampleBatch(b) => batches.push(b),
                UnitMsg::Fault { code, .. } => panic!("fault {code:?}"),
                _ => {}
            }
            htx.send(&HostMsg::Heartbeat {
                counter: edges.len() as u32,
            })
            .await
            .unwrap();
        }
        htx.send(&HostMsg::Stop).await.unwrap();
        cancel.cancel();
        (edges, batches)
    };
    let ((edges, batches), _) = tokio::join!(host, unit_task);
    drop(slave);
    for w in edges.windows(2) {
        assert_eq!(
            w[1] - w[0],
            50_000,
            "edges on the 50 ms schedule: {edges:?}"
        );
    }
    assert!(batches.len() >= 3, "{} batches", batches.len());
    for w in batches.windows(2) {
        assert_eq!(w[1].sequence, w[0].sequence + 1, "no batch lost");
        assert_eq!(
            w[1].t_first_us.0 - w[0].t_first_us.0,
            100_000,
            "20 samples at 200 Hz"
        );
    }
}
