//! The STM32F446RE's registers this firmware touches (RM0390, the reference manual), by
//! address: clocks, GPIO, USART2 with DMA1, TIM5 (the unit clock), TIM2 (the sample
//! trigger), ADC1 with DMA2, the independent watchdog. Every `unsafe` of the firmware is
//! here: volatile reads and writes of memory-mapped registers, and of the two DMA buffers.
#![allow(unsafe_code)]

use core::sync::atomic::{AtomicU32, Ordering};

// ---- addresses (RM0390 §2.2.2, memory map) ----
const RCC: usize = 0x4002_3800;
const RCC_CR: usize = RCC;
const RCC_PLLCFGR: usize = RCC + 0x04;
const RCC_CFGR: usize = RCC + 0x08;
const RCC_AHB1ENR: usize = RCC + 0x30;
const RCC_APB1ENR: usize = RCC + 0x40;
const RCC_APB2ENR: usize = RCC + 0x44;
const FLASH_ACR: usize = 0x4002_3C00;
const PWR_CR: usize = 0x4000_7000;

const GPIOA: usize = 0x4002_0000;
const GPIOB: usize = 0x4002_0400;
const GPIOC: usize = 0x4002_0800;
const MODER: usize = 0x00;
const AFRL: usize = 0x20;
const BSRR: usize = 0x18;

const USART2: usize = 0x4000_4400;
const USART_DR: usize = USART2 + 0x04;
const USART_BRR: usize = USART2 + 0x08;
const USART_CR1: usize = USART2 + 0x0C;
const USART_CR3: usize = USART2 + 0x14;

const DMA1: usize = 0x4002_6000;
const DMA2: usize = 0x4002_6400;
const DMA_LIFCR: usize = 0x08;
const DMA_HIFCR: usize = 0x0C;
/// Stream `n`'s CR; NDTR, PAR, M0AR follow at +4, +8, +0xC.
const fn stream(dma: usize, n: usize) -> usize {
    dma + 0x10 + 0x18 * n
}
const DMA_CR_EN: u32 = 1;
const DMA_CR_DIR_M2P: u32 = 0b01 << 6;
const DMA_CR_CIRC: u32 = 1 << 8;
const DMA_CR_MINC: u32 = 1 << 10;
const DMA_CR_HALFWORDS: u32 = (0b01 << 11) | (0b01 << 13);
const fn chsel(ch: u32) -> u32 {
    ch << 25
}
/// USART2_RX: DMA1 stream 5, USART2_TX: DMA1 stream 6 (channel 4); ADC1: DMA2 stream 0
/// (channel 0) (RM0390 §9.3.3, tables 28 and 29).
const RX_STREAM: usize = stream(DMA1, 5);
const TX_STREAM: usize = stream(DMA1, 6);
const ADC_STREAM: usize = stream(DMA2, 0);

const TIM2: usize = 0x4000_0000;
const TIM5: usize = 0x4000_0C00;
const TIM_CR1: usize = 0x00;
const TIM_CR2: usize = 0x04;
const TIM_DIER: usize = 0x0C;
const TIM_SR: usize = 0x10;
const TIM_EGR: usize = 0x14;
const TIM_CNT: usize = 0x24;
const TIM_CCR1: usize = 0x34;
/// Capture/compare 1: its interrupt enable (DIER), flag (SR, cleared by writing 0) and
/// software event (EGR).
const TIM_CC1: u32 = 1 << 1;
const TIM_PSC: usize = 0x28;
const TIM_ARR: usize = 0x2C;

const ADC1: usize = 0x4001_2000;
const ADC_SR: usize = ADC1;
const ADC_CR1: usize = ADC1 + 0x04;
const ADC_CR2: usize = ADC1 + 0x08;
const ADC_SMPR1: usize = ADC1 + 0x0C;
const ADC_SMPR2: usize = ADC1 + 0x10;
const ADC_SQR1: usize = ADC1 + 0x2C;
const ADC_SQR3: usize = ADC1 + 0x34;
const ADC_DR: usize = ADC1 + 0x4C;
const ADC_CCR: usize = 0x4001_2304;

/// TIM5's interrupt (RM0390 §10.2, table 38: position 50) at the NVIC: set-enable,
/// clear-enable and clear-pending registers for interrupts 32–63.
pub const TIM5_IRQ: u16 = 50;
const NVIC_ISER1: usize = 0xE000_E104;
const NVIC_ICER1: usize = 0xE000_E184;
const NVIC_ICPR1: usize = 0xE000_E284;

const IWDG_KR: usize = 0x4000_3000;
const IWDG_PR: usize = IWDG_KR + 0x04;
const IWDG_RLR: usize = IWDG_KR + 0x08;
const IWDG_SR: usize = IWDG_KR + 0x0C;

// ---- the configuration ----
/// The core clock: 8 MHz from the ST-LINK's MCO (HSE bypass) / 8 × 336 / 2 (or the
/// 16 MHz HSI / 16 × 336 / 2 when no HSE comes).
pub const CPU_HZ: u32 = 168_000_000;
/// APB1 (USART2) at CPU / 4; its timers (TIM2, TIM5) at twice that.
const PCLK1_HZ: u32 = CPU_HZ / 4;
/// TIM2's and TIM5's clock.
pub const TIMER_HZ: u32 = 2 * PCLK1_HZ;
/// The serial link: 921 600 baud 8N1 (BRR 2 + 14/16: 913 043 baud, −0.93 %).
pub const BAUD: u32 = 921_600;
/// ADC channels in scan order: A0 = PA0 (IN0), A1 = PA1 (IN1), A2 = PA4 (IN4),
/// A3 = PB0 (IN8), A4 = PC1 (IN11): the spec's channels 0 … 4.
const ADC_INPUTS: [u32; 5] = [0, 1, 4, 8, 11];
/// Scans the ADC's DMA ring holds.
pub const RING_SCANS: usize = 64;
/// Received bytes the USART's DMA ring holds (5.5 ms at 921 600 baud).
const RX_RING: usize = 512;
/// Valve outputs on GPIOB, in the order of the protocol's bits (bit 2i: line i to +p0,
/// bit 2i+1: line i to −p0; lines V1, C, V2): PB3 (D3), PB5 (D4), PB4 (D5), PB10 (D6),
/// PB8 (D15), PB9 (D14).
const VALVE_PINS: [u32; 6] = [3, 5, 4, 10, 8, 9];

fn read(addr: usize) -> u32 {
    // SAFETY: `addr` is one of the register addresses above (RM0390), aligned and always
    // mapped once its peripheral clock is on; reads have no side effect beyond the
    // documented one.
    unsafe { core::ptr::read_volatile(addr as *const u32) }
}

fn write(addr: usize, value: u32) {
    // SAFETY: as in `read`; the values written are the documented configurations.
    unsafe { core::ptr::write_volatile(addr as *mut u32, value) }
}

fn modify(addr: usize, clear: u32, set: u32) {
    write(addr, (read(addr) & !clear) | set);
}

/// Clocks at 168 MHz, the GPIO modes, USART2 with its DMA, the ADC with its DMA (not yet
/// triggered), TIM5 running at 1 MHz, every valve off.
pub fn init() {
    // Power interface and voltage scale 1 (168 MHz needs it), HSE bypass, the PLL.
    modify(RCC_APB1ENR, 0, 1 << 28);
    modify(PWR_CR, 0, 0b11 << 14);
    modify(RCC_CR, 0, (1 << 18) | (1 << 16));
    // HSERDY within ~100 000 polls (a few ms on the 16 MHz HSI); a board whose solder
    // bridges do not bring the ST-LINK's 8 MHz to PH0 runs from the HSI (16 MHz, ±1 %).
    let hse = (0..100_000).any(|_| read(RCC_CR) & (1 << 17) != 0);
    let (pllm, pllsrc) = if hse {
        (8, 1 << 22)
    } else {
        modify(RCC_CR, 1 << 16, 0);
        (16, 0)
    };
    // PLLM for 1 MHz in, PLLN 336, PLLP 2 (00), PLLQ 7 (48 MHz), PLLR 2.
    write(
        RCC_PLLCFGR,
        pllm | (336 << 6) | pllsrc | (7 << 24) | (2 << 28),
    );
    modify(RCC_CR, 0, 1 << 24);
    while read(RCC_CR) & (1 << 25) == 0 {}
    // 5 wait states at 168 MHz and 3.3 V; prefetch, instruction and data caches.
    write(FLASH_ACR, 5 | (1 << 8) | (1 << 9) | (1 << 10));
    while read(FLASH_ACR) & 0xF != 5 {}
    // AHB /1, APB1 /4 (42 MHz), APB2 /2 (84 MHz), system clock from the PLL.
    write(RCC_CFGR, (0b101 << 10) | (0b100 << 13) | 0b10);
    while (read(RCC_CFGR) >> 2) & 0b11 != 0b10 {}

    // GPIOA, B, C, DMA1, DMA2; TIM2, TIM5, USART2; ADC1.
    modify(RCC_AHB1ENR, 0, 0b111 | (1 << 21) | (1 << 22));
    modify(RCC_APB1ENR, 0, 1 | (1 << 3) | (1 << 17));
    modify(RCC_APB2ENR, 0, 1 << 8);

    set_valves(0);
    for pin in VALVE_PINS {
        modify(GPIOB + MODER, 0b11 << (2 * pin), 0b01 << (2 * pin));
    }
    // Analog inputs: PA0, PA1, PA4, PB0, PC1.
    modify(GPIOA + MODER, 0, 0b11 | (0b11 << 2) | (0b11 << 8));
    modify(GPIOB + MODER, 0, 0b11);
    modify(GPIOC + MODER, 0, 0b11 << 2);
    // PA2 (TX), PA3 (RX): alternate function 7, USART2.
    modify(GPIOA + MODER, 0b1111 << 4, 0b1010 << 4);
    modify(GPIOA + AFRL, 0xFF << 8, 0x77 << 8);

    init_usart();
    init_clock();
    init_adc();
}

fn init_usart() {
    // 42 MHz / (16 · 921 600) = 2.848: mantissa 2, fraction 14/16.
    let div16 = (PCLK1_HZ + BAUD / 2) / BAUD;
    write(USART_BRR, div16);
    write(USART_CR3, (1 << 6) | (1 << 7)); // DMAR, DMAT
    write(USART_CR1, (1 << 13) | (1 << 3) | (1 << 2)); // UE, TE, RE
                                                       // The receive ring: circular, peripheral → memory, bytes.
    write(RX_STREAM, 0);
    while read(RX_STREAM) & DMA_CR_EN != 0 {}
    write(DMA1 + DMA_HIFCR, 0b11_1101 << 6);
    write(RX_STREAM + 0x08, USART_DR as u32);
    write(RX_STREAM + 0x0C, core::ptr::addr_of!(RX_BUF) as u32);
    write(RX_STREAM + 0x04, RX_RING as u32);
    write(RX_STREAM, chsel(4) | DMA_CR_MINC | DMA_CR_CIRC | DMA_CR_EN);
}

/// TIM5 free-running at 1 MHz (32 bits: wraps every 71.6 minutes; `clock` extends it).
fn init_clock() {
    write(TIM5 + TIM_PSC, TIMER_HZ / 1_000_000 - 1);
    write(TIM5 + TIM_ARR, u32::MAX);
    write(TIM5 + TIM_EGR, 1); // load the prescaler
    write(TIM5 + TIM_CNT, 0);
    write(TIM5 + TIM_CR1, 1);
}

/// The unit clock's counter, µs (wraps at 2³²).
pub fn clock_counter() -> u32 {
    read(TIM5 + TIM_CNT)
}

/// ADC1: 12 bits, scan of the five inputs (84 + 12 ADC cycles each at 21 MHz: 22.9 µs a
/// scan), one scan per TIM2 update (TRGO), each into the DMA ring.
fn init_adc() {
    modify(ADC_CCR, 0b11 << 16, 0b01 << 16); // ADCPRE: PCLK2 / 4 = 21 MHz
    let mut smpr2 = 0;
    let mut smpr1 = 0;
    let mut sqr3 = 0;
    for (rank, &input) in ADC_INPUTS.iter().enumerate() {
        if input < 10 {
            smpr2 |= 0b100 << (3 * input);
        } else {
            smpr1 |= 0b100 << (3 * (input - 10));
        }
        sqr3 |= input << (5 * rank);
    }
    write(ADC_SMPR1, smpr1);
    write(ADC_SMPR2, smpr2);
    write(ADC_SQR3, sqr3);
    write(ADC_SQR1, (ADC_INPUTS.len() as u32 - 1) << 20);
    write(ADC_CR1, 1 << 8); // SCAN
                            // ADON, DMA, DDS; EXTEN rising edge, EXTSEL 0110: TIM2 TRGO.
    write(
        ADC_CR2,
        1 | (1 << 8) | (1 << 9) | (0b01 << 28) | (0b0110 << 24),
    );
    // TIM2: update event → TRGO.
    write(TIM2 + TIM_CR2, 0b010 << 4);
}

/// Restarts the ADC's DMA ring at scan 0 and TIM2 with one trigger per `period_us`; the
/// first trigger follows within one timer tick. Returns the TIM5 count at the start.
pub fn start_sampling(period_us: u32) -> u32 {
    stop_sampling();
    write(ADC_STREAM, 0);
    while read(ADC_STREAM) & DMA_CR_EN != 0 {}
    write(DMA2 + DMA_LIFCR, 0b11_1101);
    // An overrun (OVR) stops the ADC's DMA requests: clear it and re-arm DMA.
    modify(ADC_SR, 1 << 5, 0);
    modify(ADC_CR2, 1 << 8, 0);
    modify(ADC_CR2, 0, 1 << 8);
    write(ADC_STREAM + 0x08, ADC_DR as u32);
    write(ADC_STREAM + 0x0C, core::ptr::addr_of!(ADC_BUF) as u32);
    write(ADC_STREAM + 0x04, (RING_SCANS * ADC_INPUTS.len()) as u32);
    write(
        ADC_STREAM,
        chsel(0) | DMA_CR_HALFWORDS | DMA_CR_MINC | DMA_CR_CIRC | DMA_CR_EN,
    );
    let arr = (TIMER_HZ / 1_000_000) * period_us.max(1) - 1;
    write(TIM2 + TIM_PSC, 0);
    write(TIM2 + TIM_ARR, arr);
    write(TIM2 + TIM_CNT, arr); // the first update one tick from now
    let t = clock_counter();
    write(TIM2 + TIM_CR1, 1);
    t
}

/// Stops the sample trigger (the ring keeps the last scans).
pub fn stop_sampling() {
    write(TIM2 + TIM_CR1, 0);
}

/// The counts of scan `index` (modulo the ring), channels 0 … 4.
pub fn scan(index: u64) -> [u16; 5] {
    let base = (index % RING_SCANS as u64) as usize * ADC_INPUTS.len();
    let ring = core::ptr::addr_of!(ADC_BUF).cast::<u16>();
    core::array::from_fn(|i| {
        // SAFETY: base + i < RING_SCANS · 5, inside ADC_BUF; DMA2 writes it concurrently,
        // so the read is volatile (a half-word write is atomic on this bus).
        unsafe { core::ptr::read_volatile(ring.add(base + i)) }
    })
}

/// The next received byte, if any (from USART2's DMA ring).
pub fn uart_read(pos: &mut usize) -> Option<u8> {
    let written = RX_RING - (read(RX_STREAM + 0x04) as usize).min(RX_RING);
    let head = written % RX_RING;
    if *pos == head {
        return None;
    }
    let ring = core::ptr::addr_of!(RX_BUF).cast::<u8>();
    // SAFETY: *pos < RX_RING, inside RX_BUF, which DMA1 writes byte by byte (volatile read).
    let byte = unsafe { core::ptr::read_volatile(ring.add(*pos)) };
    *pos = (*pos + 1) % RX_RING;
    Some(byte)
}

/// True when USART2's transmit DMA is idle (its last transfer, if any, is done).
pub fn uart_tx_idle() -> bool {
    read(TX_STREAM) & DMA_CR_EN == 0
}

/// Sends `bytes` by DMA; the caller keeps them unchanged until [`uart_tx_idle`].
pub fn uart_tx_start(bytes: &[u8]) {
    if bytes.is_empty() {
        return;
    }
    write(DMA1 + DMA_HIFCR, 0b11_1101 << 16);
    write(TX_STREAM + 0x08, USART_DR as u32);
    write(TX_STREAM + 0x0C, bytes.as_ptr() as u32);
    write(TX_STREAM + 0x04, bytes.len().min(0xFFFF) as u32);
    write(
        TX_STREAM,
        chsel(4) | DMA_CR_MINC | DMA_CR_DIR_M2P | DMA_CR_EN,
    );
}

/// GPIOB's BSRR word that drives the six valve outputs to `bits` (bit 2i: line i to +p0,
/// bit 2i+1: to −p0): set the pins that are on, reset the others. Never 0.
pub fn valve_word(bits: u8) -> u32 {
    let (set, reset) = VALVE_PINS
        .iter()
        .enumerate()
        .fold((0u32, 0u32), |(s, r), (i, &pin)| {
            if bits & (1 << i) != 0 {
                (s | 1 << pin, r)
            } else {
                (s, r | 1 << pin)
            }
        });
    set | (reset << 16)
}

/// Drives the six valve outputs (bit 2i: line i to +p0, bit 2i+1: to −p0) in one write.
pub fn set_valves(bits: u8) {
    write_valves(valve_word(bits));
}

/// Drives the six valve outputs to a [`valve_word`] in one write.
pub fn write_valves(word: u32) {
    write(GPIOB + BSRR, word);
}

// ---- timer-driven edges ----
//
// The main loop arms TIM5's compare channel 1 with the next edge's due time (the unit
// clock's low 32 bits) and its BSRR word; at the compare match the interrupt writes the
// word to GPIOB (all six valve outputs in one write) and records the TIM5 count just
// after. The main loop arms, disarms and collects with interrupts masked.

/// The armed edge's BSRR word; 0: nothing armed (a valve word is never 0).
static ARMED_WORD: AtomicU32 = AtomicU32::new(0);
/// The word the interrupt wrote (0: none since the last [`take_fired`]) and the TIM5
/// count read just after the write.
static FIRED_WORD: AtomicU32 = AtomicU32::new(0);
static FIRED_AT: AtomicU32 = AtomicU32::new(0);

/// TIM5's compare interrupt: the edge's one GPIO write, first.
#[inline(always)]
pub fn on_edge_compare() {
    let word = ARMED_WORD.load(Ordering::Relaxed);
    if word != 0 {
        write(GPIOB + BSRR, word);
        FIRED_AT.store(read(TIM5 + TIM_CNT), Ordering::Relaxed);
        FIRED_WORD.store(word, Ordering::Relaxed);
        ARMED_WORD.store(0, Ordering::Relaxed);
    }
    write(TIM5 + TIM_DIER, 0);
    write(TIM5 + TIM_SR, !TIM_CC1);
    // The flag's clear reaches the timer before the handler returns (no second entry).
    let _ = read(TIM5 + TIM_SR);
}

/// Arms the compare for TIM5 count `due_low` (call with interrupts masked): the interrupt
/// writes `word` then. A due time the counter has already reached (or reaches while this
/// runs) fires at once, by a software compare event.
pub fn arm_edge(due_low: u32, word: u32) {
    write(TIM5 + TIM_DIER, 0);
    write(TIM5 + TIM_CCR1, due_low);
    write(TIM5 + TIM_SR, !TIM_CC1);
    ARMED_WORD.store(word, Ordering::Relaxed);
    write(TIM5 + TIM_DIER, TIM_CC1);
    // Reached: at or past `due_low` by less than half the counter's range.
    if clock_counter().wrapping_sub(due_low) < 1 << 31 {
        write(TIM5 + TIM_EGR, TIM_CC1);
    }
}

/// Disarms the compare (call with interrupts masked); an edge that already fired stays
/// recorded for [`take_fired`].
pub fn disarm_edge() {
    ARMED_WORD.store(0, Ordering::Relaxed);
    write(TIM5 + TIM_DIER, 0);
    write(TIM5 + TIM_SR, !TIM_CC1);
    write(NVIC_ICPR1, 1 << (TIM5_IRQ - 32));
}

/// The edge the interrupt wrote since the last call, if any: its word and the TIM5 count
/// just after the write (call with interrupts masked).
pub fn take_fired() -> Option<(u32, u32)> {
    // Interrupts are masked: a load and a store (no exclusive-access loop).
    let word = FIRED_WORD.load(Ordering::Relaxed);
    FIRED_WORD.store(0, Ordering::Relaxed);
    (word != 0).then(|| (word, FIRED_AT.load(Ordering::Relaxed)))
}

/// Lets TIM5's interrupt through at the NVIC (its source, CC1IE, stays off until armed).
pub fn enable_edge_interrupt() {
    write(NVIC_ISER1, 1 << (TIM5_IRQ - 32));
}

/// Masks TIM5's interrupt at the NVIC (the panic handler: no edge after the safe state).
pub fn disable_edge_interrupt() {
    write(NVIC_ICER1, 1 << (TIM5_IRQ - 32));
}

/// The independent watchdog: LSI (32 kHz) / 4, reload 400: a reset 50 ms (34 … 94 ms over
/// the LSI's tolerance) after the last [`feed_watchdog`]. It cannot be stopped.
pub fn start_watchdog() {
    write(IWDG_KR, 0xCCCC);
    write(IWDG_KR, 0x5555);
    write(IWDG_PR, 0);
    write(IWDG_RLR, 400);
    while read(IWDG_SR) & 0b11 != 0 {}
    feed_watchdog();
}

/// Reloads the independent watchdog.
pub fn feed_watchdog() {
    write(IWDG_KR, 0xAAAA);
}

/// The ADC's DMA ring: RING_SCANS scans of five half-words.
static mut ADC_BUF: [u16; RING_SCANS * 5] = [0; RING_SCANS * 5];
/// USART2's receive ring.
static mut RX_BUF: [u8; RX_RING] = [0; RX_RING];

/// The most cycles one pass of the main loop took (DWT cycle counter), for a probe to read
/// (`probe-rs read --chip STM32F446RETx b32 <address of PUMPBENCH_MAX_PASS_CYCLES> 1`).
#[no_mangle]
pub static PUMPBENCH_MAX_PASS_CYCLES: AtomicU32 = AtomicU32::new(0);

/// Records one pass of `cycles`.
pub fn record_pass(cycles: u32) {
    PUMPBENCH_MAX_PASS_CYCLES.fetch_max(cycles, Ordering::Relaxed);
}
