//! pumpbench reference firmware on the LM3S6965 evaluation board as QEMU emulates it.
//!
//! ```text
//!  UART0 rx ──► Rx (FrameDecoder<HostMsg>) ──► UnitCore ──► Tx (encode_frame, ring) ──► UART0 tx
//!  SysTick (unit clock) ────────────────► advance ──► StandIn: GPIO B valves, ADC stand-in
//! ```
//!
//! The behaviour is `pumpbench-unit-core` (the same code as `pumpbench sim-unit`); the
//! board-independent loop (decoder, core, tx ring) is `pumpbench-fw-common`; this file
//! ties it to the board. Between events it sleeps (`wfi`) until the next one is due
//! (`UnitCore::next_event_due`, on timer 0) or a byte arrives (UART0's receive interrupt),
//! so an edge is applied within one wake-up of its due time. Sleeping matters under QEMU
//! too: a loop that polls keeps one host core busy, and the host's scheduler then
//! preempts it for milliseconds at a time, which lands edges late on the unit clock.
#![no_std]
#![no_main]

mod clock;
mod hw;
mod standin;

use cortex_m_rt::entry;
use firmware_protocol::{UnitMicros, MAX_FRAME_SIZE};
use pumpbench_fw_common::{service, Rx, Tx};
use pumpbench_unit_core::{UnitCore, UnitIdentity};

/// What this firmware reports in HelloReply.
const IDENTITY: UnitIdentity = UnitIdentity::reference(10_000);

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
        if !tx.is_empty() {
            // The transmit FIFO is full: a pause without register access (every UART
            // or SysTick read takes QEMU's global lock, and a loop that polls them back
            // to back starves QEMU's I/O thread), then drain again.
            cortex_m::asm::delay(BUSY_SPIN_CYCLES);
            continue;
        }
        sleep_until(core.next_event_due());
    }
}

/// The pause of the main loop while frames wait for the transmit FIFO, core cycles.
const BUSY_SPIN_CYCLES: u32 = 4_000;

/// Sleeps until `due` (unit time) or until a byte arrives, whichever is first.
///
/// Interrupts are masked while the conditions are checked and during `wfi` (which wakes
/// on a pending enabled interrupt even so), so that a byte or the alarm arriving between
/// the check and the sleep cannot be missed. Unmasked, the pending interrupt's handler
/// ([`DefaultHandler`]) disables it at the NVIC; it is enabled again before each sleep.
fn sleep_until(due: Option<UnitMicros>) {
    cortex_m::interrupt::free(|_| {
        if hw::uart_rx_ready() {
            return;
        }
        let now = clock::now();
        if let Some(due) = due {
            let Some(wait_us) = due.0.checked_sub(now.0).filter(|&us| us > 0) else {
                return;
            };
            let cycles = wait_us.saturating_mul(u64::from(hw::CPU_HZ)) / 1_000_000;
            hw::alarm_after(u32::try_from(cycles).unwrap_or(u32::MAX));
            hw::irq_enable(hw::IRQ_TIMER0A);
        }
        hw::irq_enable(hw::IRQ_UART0);
        cortex_m::asm::wfi();
    });
    hw::alarm_cancel();
}

/// Every interrupt but SysTick: UART0's receive and timer 0's alarm only wake the main
/// loop, so the handler disables the one that fired (its source stays asserted until the
/// main loop has read the FIFO or cancelled the alarm).
#[cortex_m_rt::exception]
#[allow(
    unsafe_code,
    reason = "cortex-m-rt requires DefaultHandler to be declared unsafe"
)]
unsafe fn DefaultHandler(irqn: i16) {
    if let Ok(irq) = u16::try_from(irqn) {
        hw::irq_disable(irq);
    }
}

#[panic_handler]
fn panic(_: &core::panic::PanicInfo) -> ! {
    // The safe state: every line vented.
    hw::set_valves(0);
    loop {
        cortex_m::asm::wfi();
    }
}
