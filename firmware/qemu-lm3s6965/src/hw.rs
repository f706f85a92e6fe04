//! The LM3S6965's registers this firmware touches, as QEMU's `lm3s6965evb` emulates them:
//! the peripheral clock gates, UART0 (a PL011), GPIO port B (a PL061, the valve
//! outputs), general-purpose timer 0 (the wake-up alarm) and the NVIC's enable bits. Every `unsafe` of the firmware is here: volatile reads and writes of
//! memory-mapped registers at their documented addresses.
#![allow(unsafe_code)]

/// System control: the peripheral clock gates.
const SYSCTL_RCGC1: usize = 0x400F_E104;
const SYSCTL_RCGC2: usize = 0x400F_E108;

const UART0: usize = 0x4000_C000;
const UART_DR: usize = UART0;
const UART_FR: usize = UART0 + 0x18;
const UART_IBRD: usize = UART0 + 0x24;
const UART_FBRD: usize = UART0 + 0x28;
const UART_LCRH: usize = UART0 + 0x2C;
const UART_CTL: usize = UART0 + 0x30;
const UART_IM: usize = UART0 + 0x38;
const FR_RXFE: u32 = 1 << 4;
const FR_TXFF: u32 = 1 << 5;
/// UART interrupt mask: receive (QEMU raises it while the receive FIFO holds a byte).
const IM_RX: u32 = 1 << 4;

/// General-purpose timer 0, as one 32-bit one-shot down-counter on the core clock.
const TIMER0: usize = 0x4003_0000;
const GPTM_CFG: usize = TIMER0;
const GPTM_TAMR: usize = TIMER0 + 0x04;
const GPTM_CTL: usize = TIMER0 + 0x0C;
const GPTM_IMR: usize = TIMER0 + 0x18;
const GPTM_ICR: usize = TIMER0 + 0x24;
const GPTM_TAILR: usize = TIMER0 + 0x28;
/// Timer A time-out (interrupt mask and clear bit).
const GPTM_TATO: u32 = 1;

/// NVIC set-enable and clear-enable registers for interrupts 0–31.
const NVIC_ISER0: usize = 0xE000_E100;
const NVIC_ICER0: usize = 0xE000_E180;
/// Interrupt numbers (LM3S6965 vector table): UART0 and timer 0 A.
pub const IRQ_UART0: u16 = 5;
pub const IRQ_TIMER0A: u16 = 19;

const GPIOB: usize = 0x4000_5000;
/// Data register with address mask bits 2..9 all set: writes reach all eight pins.
const GPIOB_DATA_ALL: usize = GPIOB + 0x3FC;
const GPIOB_DIR: usize = GPIOB + 0x400;
const GPIOB_DEN: usize = GPIOB + 0x51C;

/// The core clock, Hz: the LM3S6965's reset configuration as QEMU's `lm3s6965evb` runs it
/// (RCC SYSDIV 15: the 200 MHz PLL / 16 = 12.5 MHz; measured against the host clock).
pub const CPU_HZ: u32 = 12_500_000;

fn read(addr: usize) -> u32 {
    // SAFETY: `addr` is one of the register addresses above (LM3S6965 data sheet), aligned
    // and always mapped; reading them has no side effect beyond the documented one.
    unsafe { core::ptr::read_volatile(addr as *const u32) }
}

fn write(addr: usize, value: u32) {
    // SAFETY: as in `read`; the values written are the documented configurations.
    unsafe { core::ptr::write_volatile(addr as *mut u32, value) }
}

/// UART0 at 115 200 baud 8N1 with FIFOs (QEMU does not pace the UART: bytes move as fast
/// as the host reads them), PB0–PB5 outputs (all off). The clock stays at its reset value.
pub fn init() {
    write(SYSCTL_RCGC1, read(SYSCTL_RCGC1) | 1 | (1 << 16)); // UART0, timer 0
    write(SYSCTL_RCGC2, read(SYSCTL_RCGC2) | (1 << 1)); // GPIO B
                                                        // 12.5 MHz / (16 · 115 200) = 6.782 → IBRD 6, FBRD round(0.782 · 64) = 50.
    write(UART_CTL, 0);
    write(UART_IBRD, 6);
    write(UART_FBRD, 50);
    write(UART_LCRH, (0b11 << 5) | (1 << 4)); // 8 bits, FIFOs on
    write(UART_CTL, (1 << 9) | (1 << 8) | 1); // RXE, TXE, UARTEN
    write(UART_IM, IM_RX);
    write(GPTM_CTL, 0);
    write(GPTM_CFG, 0); // one 32-bit timer
    write(GPTM_TAMR, 1); // one-shot
    write(GPTM_IMR, GPTM_TATO);
    write(GPIOB_DIR, 0x3F);
    write(GPIOB_DEN, 0x3F);
    set_valves(0);
}

/// The next received byte, if any.
pub fn uart_read() -> Option<u8> {
    if read(UART_FR) & FR_RXFE != 0 {
        None
    } else {
        Some((read(UART_DR) & 0xFF) as u8)
    }
}

/// Sends `byte` if the transmit FIFO has room; false when it is full.
pub fn uart_try_write(byte: u8) -> bool {
    if read(UART_FR) & FR_TXFF != 0 {
        return false;
    }
    write(UART_DR, u32::from(byte));
    true
}

/// Drives the six solenoid outputs PB0–PB5 (bit 2i: line i to +p0, bit 2i+1: to −p0).
pub fn set_valves(bits: u8) {
    write(GPIOB_DATA_ALL, u32::from(bits & 0x3F));
}

/// Arms timer 0 to time out after `cycles` core cycles (at least 1), replacing any alarm.
pub fn alarm_after(cycles: u32) {
    write(GPTM_CTL, 0);
    write(GPTM_ICR, GPTM_TATO);
    write(GPTM_TAILR, cycles.max(1));
    write(GPTM_CTL, 1);
}

/// Stops timer 0 and clears its time-out.
pub fn alarm_cancel() {
    write(GPTM_CTL, 0);
    write(GPTM_ICR, GPTM_TATO);
}

/// Enables interrupt `irq` (0–31) at the NVIC, so that it wakes `wfi`.
pub fn irq_enable(irq: u16) {
    write(NVIC_ISER0, 1 << (irq & 31));
}

/// Disables interrupt `irq` (0–31) at the NVIC.
pub fn irq_disable(irq: u16) {
    write(NVIC_ICER0, 1 << (irq & 31));
}

/// Whether the receive FIFO holds a byte.
pub fn uart_rx_ready() -> bool {
    read(UART_FR) & FR_RXFE == 0
}
