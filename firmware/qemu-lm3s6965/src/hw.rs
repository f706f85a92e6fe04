//! The LM3S6965's registers this firmware touches, as QEMU's `lm3s6965evb` emulates them:
//! the system-control clock divider, UART0 (a PL011) and GPIO port B (a PL061, the valve
//! outputs). Every `unsafe` of the firmware is here: volatile reads and writes of
//! memory-mapped registers at their documented addresses.
#![allow(unsafe_code)]

/// System control: RCC (clock configuration) and the peripheral clock gates.
const SYSCTL_RCC: usize = 0x400F_E060;
const SYSCTL_RCGC1: usize = 0x400F_E104;
const SYSCTL_RCGC2: usize = 0x400F_E108;

const UART0: usize = 0x4000_C000;
const UART_DR: usize = UART0;
const UART_FR: usize = UART0 + 0x18;
const UART_IBRD: usize = UART0 + 0x24;
const UART_FBRD: usize = UART0 + 0x28;
const UART_LCRH: usize = UART0 + 0x2C;
const UART_CTL: usize = UART0 + 0x30;
const FR_RXFE: u32 = 1 << 4;
const FR_TXFF: u32 = 1 << 5;

const GPIOB: usize = 0x4000_5000;
/// Data register with address mask bits 2..9 all set: writes reach all eight pins.
const GPIOB_DATA_ALL: usize = GPIOB + 0x3FC;
const GPIOB_DIR: usize = GPIOB + 0x400;
const GPIOB_DEN: usize = GPIOB + 0x51C;

/// The core clock after [`init`], Hz: the 200 MHz PLL divided by 4 (SYSDIV 3).
pub const CPU_HZ: u32 = 50_000_000;

fn read(addr: usize) -> u32 {
    // SAFETY: `addr` is one of the register addresses above (LM3S6965 data sheet), aligned
    // and always mapped; reading them has no side effect beyond the documented one.
    unsafe { core::ptr::read_volatile(addr as *const u32) }
}

fn write(addr: usize, value: u32) {
    // SAFETY: as in `read`; the values written are the documented configurations.
    unsafe { core::ptr::write_volatile(addr as *mut u32, value) }
}

/// Clock at 50 MHz, UART0 at 921 600 baud 8N1 with FIFOs, PB0–PB5 outputs (all off).
pub fn init() {
    // SYSDIV = 3 (/4), USESYSDIV, PLL on (PWRDN and BYPASS cleared), 8 MHz crystal.
    let rcc = read(SYSCTL_RCC);
    let rcc = (rcc & !(0xF << 23) & !(1 << 13) & !(1 << 11) & !(0x1F << 6))
        | (3 << 23)
        | (1 << 22)
        | (0xE << 6);
    write(SYSCTL_RCC, rcc);
    write(SYSCTL_RCGC1, read(SYSCTL_RCGC1) | 1); // UART0
    write(SYSCTL_RCGC2, read(SYSCTL_RCGC2) | (1 << 1)); // GPIO B
    // 50 MHz / (16 · 921 600) = 3.391 → IBRD 3, FBRD round(0.391 · 64) = 25.
    write(UART_CTL, 0);
    write(UART_IBRD, 3);
    write(UART_FBRD, 25);
    write(UART_LCRH, (0b11 << 5) | (1 << 4)); // 8 bits, FIFOs on
    write(UART_CTL, (1 << 9) | (1 << 8) | 1); // RXE, TXE, UARTEN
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

/// True when a received byte waits.
pub fn uart_rx_ready() -> bool {
    read(UART_FR) & FR_RXFE == 0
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
