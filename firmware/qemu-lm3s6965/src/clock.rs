//! The unit clock: SysTick on the core clock with its full 24-bit period (1.34 s at
//! 12.5 MHz); the interrupt counts the wraps, and microseconds since boot = (wraps · 2²⁴ +
//! the counter's progress) / 12.5. A long period loses no wrap when the emulator is
//! descheduled by its host for a while: a 100-µs tick counted this way ran at a tenth of
//! real time on a loaded 2-core host (measured), because QEMU merges the wraps it missed.

use core::cell::Cell;

use cortex_m::interrupt::{self, Mutex};
use cortex_m::peripheral::syst::SystClkSource;
use cortex_m::peripheral::{SCB, SYST};
use cortex_m_rt::exception;
use firmware_protocol::UnitMicros;

use crate::hw::CPU_HZ;

/// SysTick period, cycles (the counter's full 24 bits).
const CYCLES_PER_TICK: u32 = 1 << 24;

static TICKS: Mutex<Cell<u64>> = Mutex::new(Cell::new(0));

/// Starts the clock at 0.
pub fn start(syst: &mut SYST) {
    syst.set_clock_source(SystClkSource::Core);
    syst.set_reload(CYCLES_PER_TICK - 1);
    syst.clear_current();
    syst.enable_interrupt();
    syst.enable_counter();
}

/// The unit time now.
pub fn now() -> UnitMicros {
    let cycles = interrupt::free(|cs| {
        let mut ticks = TICKS.borrow(cs).get();
        let mut current = SYST::get_current();
        if SCB::is_pendst_pending() {
            // The counter wrapped after interrupts were masked: count that tick here.
            current = SYST::get_current();
            ticks += 1;
        }
        ticks * u64::from(CYCLES_PER_TICK)
            + u64::from(CYCLES_PER_TICK - 1 - current.min(CYCLES_PER_TICK - 1))
    });
    UnitMicros(cycles * 1_000_000 / u64::from(CPU_HZ))
}

#[exception]
fn SysTick() {
    interrupt::free(|cs| {
        let t = TICKS.borrow(cs);
        t.set(t.get().wrapping_add(1));
    });
}
