//! pumpbench reference firmware on the LM3S6965 evaluation board as QEMU emulates it.
//!
//! ```text
//!  UART0 rx ──► Rx (FrameDecoder<HostMsg>) ──► UnitCore ──► Tx (encode_frame, ring) ──► UART0 tx
//!  SysTick (unit clock) ────────────────► advance ──► StandIn: GPIO B valves, ADC stand-in
//! ```
//!
//! The behaviour is `pumpbench-unit-core` (the same code as `pumpbench sim-unit`); the
//! board-independent loop (decoder, core, tx ring) is `pumpbench-fw-common`; this file
//! ties it to the board. It polls (no sleep), so an edge is applied within one loop pass
//! (microseconds) of its due time; a board with a compare timer would sleep until
//! `UnitCore::next_event_due` instead.
#![no_std]
#![no_main]

mod clock;
mod hw;
mod standin;

use cortex_m_rt::entry;
use firmware_protocol::{Capabilities, FirmwareVersion, MAX_FRAME_SIZE};
use pumpbench_fw_common::{service, Rx, Tx};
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

/// Sends queued bytes while UART0's transmit FIFO has room.
fn drain(tx: &mut Tx<TX_RING_BYTES>) {
    while let Some(b) = tx.front() {
        if !hw::uart_try_write(b) {
            break;
        }
        tx.pop();
    }
}

static mut TX: Tx<TX_RING_BYTES> = Tx::new();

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
    let mut rx = Rx::new();
    // The ring is 8 KiB: a static, not the stack. `main` is entered once (cortex-m-rt
    // `entry`), so this is the only reference.
    #[allow(unsafe_code)]
    // SAFETY: `main` runs once and no interrupt handler touches TX.
    let tx: &mut Tx<TX_RING_BYTES> = unsafe { &mut *core::ptr::addr_of_mut!(TX) };
    loop {
        while let Some(byte) = hw::uart_read() {
            rx.feed(clock::now(), byte, &mut core, &mut board, tx);
            drain(tx);
        }
        service(clock::now(), &mut core, &mut board, tx);
        drain(tx);
        if tx.is_empty() {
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
