//! pumpbench firmware for the ST Nucleo-F446RE (STM32F446RE, Cortex-M4F at 168 MHz).
//!
//! ```text
//!  USART2 rx ─DMA1 ring─► Rx (FrameDecoder<HostMsg>) ─► UnitCore ─► Tx (encode, ring) ─DMA1─► USART2 tx
//!  TIM5 (1 MHz, unit clock) ──────────────► service ─► advance ─► Nucleo::set_lines
//!  UnitCore::next_output ─► Nucleo::sync ─► TIM5 compare ─interrupt─► GPIOB valves
//!  TIM2 (sample period) ─TRGO─► ADC1 scan of 5 inputs ─DMA2 ring─► Nucleo::sample
//!  IWDG: reset 50 ms after the loop stops (outputs off at reset: every line vented)
//! ```
//!
//! USART2 is wired to the ST-LINK's virtual COM port (the Nucleo's USB connector), so the
//! host opens it as `/dev/ttyACM0@921600`. The behaviour is `pumpbench-unit-core`, the
//! loop `pumpbench-fw-common` (the same as the QEMU firmware's); this file ties them to
//! the board. Edges are timer-driven: after every call into the core the loop arms TIM5's
//! compare with the core's next output change, and the compare interrupt writes the
//! valves at the due time (board.rs); the loop polls for everything else.
#![no_std]
#![no_main]

mod board;
mod clock;
mod hw;

use cortex_m::peripheral::DWT;
use cortex_m_rt::entry;
use firmware_protocol::MAX_FRAME_SIZE;
use pumpbench_fw_common::{service, Rx, Tx};
use pumpbench_unit_core::{UnitCore, UnitIdentity};

/// What this firmware reports in HelloReply. 8 kHz × 5 channels is what 921 600 baud
/// carries (10.4 wire bytes per sample of 5 channels in batches of 48: 83 kB/s of 92 kB/s).
const IDENTITY: UnitIdentity = UnitIdentity::reference(8_000);

/// Bytes queued for USART2: 16 full-size frames (87 ms of the link at 921 600 baud).
const TX_RING_BYTES: usize = 16 * MAX_FRAME_SIZE;

/// The transmit DMA's transfer in flight, bytes.
struct TxDma {
    in_flight: usize,
}

impl TxDma {
    /// Retires a finished transfer and starts the next contiguous run of queued bytes.
    fn pump(&mut self, tx: &mut Tx<TX_RING_BYTES>) {
        if !hw::uart_tx_idle() {
            return;
        }
        tx.consume(self.in_flight);
        let next = tx.contiguous();
        self.in_flight = next.len().min(0xFFFF);
        hw::uart_tx_start(next.get(..self.in_flight).unwrap_or(&[]));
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
    cp.DCB.enable_trace();
    cp.DWT.enable_cycle_counter();
    let Ok(mut core) = UnitCore::new(IDENTITY, clock::now()) else {
        loop {
            cortex_m::asm::wfi();
        }
    };
    hw::start_watchdog();
    let mut board = board::Nucleo::new();
    hw::enable_edge_interrupt();
    let mut rx = Rx::new();
    let mut rx_pos = 0usize;
    let mut tx_dma = TxDma { in_flight: 0 };
    // The ring is 8 KiB: a static, not the stack. `main` is entered once (cortex-m-rt
    // `entry`), so this is the only reference.
    #[allow(unsafe_code)]
    // SAFETY: `main` runs once and no interrupt handler touches TX.
    let tx: &mut Tx<TX_RING_BYTES> = unsafe { &mut *core::ptr::addr_of_mut!(TX) };
    loop {
        let pass_start = DWT::cycle_count();
        hw::feed_watchdog();
        while let Some(byte) = hw::uart_read(&mut rx_pos) {
            rx.feed(clock::now(), byte, &mut core, &mut board, tx);
            board.sync(core.next_output(), core.lines());
        }
        let now = clock::now();
        board.poll(now);
        service(now, &mut core, &mut board, tx);
        // Every pass (not only after a service): a plan beyond the compare's horizon is
        // armed once it comes within it.
        board.sync(core.next_output(), core.lines());
        tx_dma.pump(tx);
        hw::record_pass(DWT::cycle_count().wrapping_sub(pass_start));
    }
}

/// TIM5's compare (the only interrupt enabled): the armed edge's GPIO write. The vector
/// table is cortex-m-rt's (no device crate), so every interrupt enters here.
#[cortex_m_rt::exception]
#[allow(
    unsafe_code,
    reason = "cortex-m-rt requires DefaultHandler to be declared unsafe"
)]
unsafe fn DefaultHandler(_irqn: i16) {
    hw::on_edge_compare();
}

#[panic_handler]
fn panic(_: &core::panic::PanicInfo) -> ! {
    // The safe state: every line vented, no armed edge after it; the watchdog then resets
    // the MCU.
    cortex_m::interrupt::disable();
    hw::disable_edge_interrupt();
    hw::set_valves(0);
    loop {
        cortex_m::asm::nop();
    }
}
