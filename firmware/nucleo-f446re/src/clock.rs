//! The unit clock: TIM5's 32-bit microsecond counter, extended to 64 bits by counting its
//! wraps on every read (the main loop reads it far more often than every 71 minutes).

use core::cell::Cell;

use cortex_m::interrupt::{self, Mutex};
use firmware_protocol::UnitMicros;

use crate::hw;

/// The last value read, µs since boot.
static LAST: Mutex<Cell<u64>> = Mutex::new(Cell::new(0));

/// The unit time now.
pub fn now() -> UnitMicros {
    interrupt::free(|cs| {
        let last = LAST.borrow(cs);
        let before = last.get();
        let counter = u64::from(hw::clock_counter());
        let mut high = before & !0xFFFF_FFFF;
        if counter < before & 0xFFFF_FFFF {
            high += 1 << 32;
        }
        let t = high | counter;
        last.set(t);
        UnitMicros(t)
    })
}
