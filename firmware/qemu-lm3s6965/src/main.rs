//! pumpbench reference firmware on the LM3S6965 evaluation board as QEMU emulates it.
//!
//! ```text
//!  UART0 rx ──► FrameDecoder<HostMsg> ──► UnitCore ──► encode_frame ──► tx ring ──► UART0 tx
//!  SysTick (unit clock) ────────────────► advance ──► StandIn: GPIO B valves, ADC stand-in
//! ```
//!
//! The behaviour is `pumpbench-unit-core` (the same code as `pumpbench sim-unit`); this
//! file is the I/O loop. It polls (no sleep), so an edge is applied within one loop pass
//! (microseconds) of its due time; a board with a compare timer would sleep until
//! `UnitCore::next_event_due` instead.
#![no_std]
#![no_main]

mod clock;
mod hw;
mod standin;

use cortex_m_rt::entry;
use firmware_protocol::{
    encode_frame, Capabilities, CommandKind, FaultCode, Feed, FirmwareVersion, FrameError,
    HostMsgDecoder, UnitMsg, MAX_FRAME_SIZE,
};
use heapless::Deque;
use pumpbench_unit_core::{UnitCore, UnitIdentity};

/// What this firmware reports in HelloReply.
const IDENTITY: UnitIdentity = UnitIdentity {
    capabilities: Capabilities {
        channel_count: 5,
        adc_bits: 12,
        max_sample_rate_hz: 10_000,
        max_sequence_steps: 16,
        schedule_queue_len: 16,
        has_can: false,
        has_serial: true,
        has_line_pressure_sensors: true,
    },
    firmware_version: FirmwareVersion {
        major: 0,
        minor: 1,
        patch: 0,
    },
    hardware_max_pa: 100_000,
};

/// Bytes queued for UART0: 16 full-size frames.
const TX_RING_BYTES: usize = 16 * MAX_FRAME_SIZE;

/// Outgoing frames; a batch that does not fit is dropped and reported as AdcOverrun.
struct Tx {
    ring: Deque<u8, TX_RING_BYTES>,
    overrun: u8,
    scratch: [u8; MAX_FRAME_SIZE],
}

impl Tx {
    fn push(&mut self, msg: &UnitMsg) {
        if self.overrun > 0 {
            let fault = UnitMsg::Fault {
                t_unit_us: clock::now(),
                code: FaultCode::AdcOverrun,
                detail: self.overrun,
            };
            if self.enqueue(&fault) {
                self.overrun = 0;
            }
        }
        if !self.enqueue(msg) && matches!(msg, UnitMsg::SampleBatch(_)) {
            self.overrun = self.overrun.saturating_add(1);
        }
    }

    /// Encodes `msg` into the ring; false (nothing queued) when it does not fit.
    fn enqueue(&mut self, msg: &UnitMsg) -> bool {
        let Ok(frame) = encode_frame(msg, &mut self.scratch) else {
            return false;
        };
        if self.ring.capacity() - self.ring.len() < frame.len() {
            return false;
        }
        for &b in frame.iter() {
            // Room was checked above.
            let _ = self.ring.push_back(b);
        }
        true
    }

    fn drain(&mut self) {
        while let Some(&b) = self.ring.front() {
            if !hw::uart_try_write(b) {
                break;
            }
            self.ring.pop_front();
        }
    }
}

/// The tag of a frame that passed its CRC but is no known command, if that is why it failed.
fn unknown_tag(error: &FrameError, rejected: Option<u8>) -> Option<u8> {
    match (error, rejected) {
        (FrameError::Decode { .. }, Some(tag)) if usize::from(tag) >= CommandKind::ALL.len() => {
            Some(tag)
        }
        _ => None,
    }
}

static mut TX: Tx = Tx {
    ring: Deque::new(),
    overrun: 0,
    scratch: [0; MAX_FRAME_SIZE],
};

#[entry]
fn main() -> ! {
    hw::init();
    let Some(mut cp) = cortex_m::Peripherals::take() else {
        loop {
            cortex_m::asm::wfi();
        }
    };
    clock::start(&mut cp.SYST);
    let Ok(mut core) = UnitCore::new(IDENTITY, clock::now()) else {
        loop {
            cortex_m::asm::wfi();
        }
    };
    let mut board = standin::StandIn::new();
    let mut decoder = HostMsgDecoder::new();
    // The ring is 8 KiB: a static, not the stack. `main` is entered once (cortex-m-rt
    // `entry`), so this is the only reference.
    #[allow(unsafe_code)]
    // SAFETY: `main` runs once and no interrupt handler touches TX.
    let tx: &mut Tx = unsafe { &mut *core::ptr::addr_of_mut!(TX) };
    loop {
        while let Some(byte) = hw::uart_read() {
            let now = clock::now();
            let mut out = |m: UnitMsg| tx.push(&m);
            match decoder.feed(core::slice::from_ref(&byte)) {
                Feed::Consumed => {}
                Feed::Message { msg, .. } => core.on_message(now, &msg, &mut board, &mut out),
                Feed::Error { error, .. } => {
                    match unknown_tag(&error, decoder.rejected_first_byte()) {
                        Some(tag) => core.on_unknown_command(now, tag, &mut board, &mut out),
                        None => core.on_frame_errors(now, 1, &mut board, &mut out),
                    }
                }
            }
            tx.drain();
        }
        let now = clock::now();
        let due = core.next_event_due();
        if due.is_some_and(|t| t <= now) {
            core.advance(now, &mut board, &mut |m| tx.push(&m));
        }
        tx.drain();
        if tx.ring.is_empty() {
            // A pause without register access: every UART or SysTick read takes QEMU's
            // global lock, and a loop that polls them back to back starves QEMU's I/O
            // thread, which then feeds the UART's receive FIFO only every few ms.
            cortex_m::asm::delay(IDLE_SPIN_CYCLES);
        }
    }
}

/// The idle pause of the main loop, core cycles (a few µs of host time under QEMU, well
/// within one sample period at 10 kHz).
const IDLE_SPIN_CYCLES: u32 = 4_000;

#[panic_handler]
fn panic(_: &core::panic::PanicInfo) -> ! {
    // The safe state: every line vented.
    hw::set_valves(0);
    loop {
        cortex_m::asm::wfi();
    }
}
