//! The unit core's per-sample work, counted on the emulated Cortex-M3: not a firmware, a
//! measurement (tools/fw_budget.sh runs it under `qemu-system-arm -icount`).
//!
//! Under `-icount shift=N` QEMU advances its virtual clock by 2^N ns per executed guest
//! instruction, so SysTick (on the core clock) counts instructions. The harness calibrates
//! that ratio on a loop of known length, then runs the reference firmware's code path at
//! 10 kHz × 5 channels in batches of 48 (a Configure, Start Now, one `advance` per sample
//! period with a board that returns counts at once, every message encoded into the
//! firmware's transmit ring as `pumpbench-fw-common` does) and prints, per sample:
//! instructions in `UnitCore::advance` (the event, the board's sample, the limit checks,
//! the counts into the batch), in encoding (a batch's frame: postcard, CRC-32, COBS, into
//! the ring; spread over its 48 samples), and the most in one sample period. It also says
//! whether the DWT cycle counter advances (QEMU 7.2 does not implement it).
#![no_std]
#![no_main]

#[allow(
    dead_code,
    reason = "the measurement uses only the UART of the firmware's hw module"
)]
#[path = "../hw.rs"]
mod hw;

use core::fmt::Write;

use cortex_m::peripheral::syst::SystClkSource;
use cortex_m::peripheral::{DWT, SYST};
use cortex_m_rt::entry;
use firmware_protocol::{
    ChannelMask, HostMsg, LineState, LineStates, StartTime, UnitConfig, UnitMicros, UnitMsg,
    MAX_FRAME_SIZE,
};
use pumpbench_fw_common::Tx;
use pumpbench_unit_core::{Board, Counts, UnitCore, UnitIdentity};

/// 10 kHz × 5 channels: the budget point.
const RATE_HZ: u32 = 10_000;
const PERIOD_US: u64 = 100;
/// 100 batches of 48 samples.
const SAMPLES: u64 = 4_800;
/// Iterations of the calibration loop (12 instructions each).
const CALIBRATION_LOOPS: u32 = 20_000;
const INSTRUCTIONS_PER_LOOP: u32 = 12;

/// A board whose ADC answers at once: counts near mid-scale that change every sample
/// (line channels within the limits), valves that change when told.
struct Bench {
    k: u16,
}

impl Board for Bench {
    fn set_lines(&mut self, due: UnitMicros, _lines: LineStates) -> UnitMicros {
        due
    }

    fn sample(&mut self, _t: UnitMicros) -> Counts {
        self.k = self.k.wrapping_add(7);
        let wobble = self.k % 64;
        [
            1_900 + wobble,
            2_100 - wobble,
            2_048 + wobble,
            2_048 - wobble,
            2_000 + wobble,
        ]
    }
}

/// SysTick as a 64-bit count of core cycles (emulated: instructions × the icount ratio),
/// read often enough that the 24-bit counter never wraps twice between reads.
struct Ticks {
    last: u32,
    total: u64,
}

impl Ticks {
    fn now(&mut self) -> u64 {
        let current = SYST::get_current();
        // SysTick counts down from 2²⁴ − 1.
        self.total += u64::from(self.last.wrapping_sub(current) & 0x00FF_FFFF);
        self.last = current;
        self.total
    }
}

struct Uart;

impl Write for Uart {
    fn write_str(&mut self, s: &str) -> core::fmt::Result {
        for b in s.bytes() {
            while !hw::uart_try_write(b) {}
        }
        Ok(())
    }
}

fn calibration_loop() {
    for _ in 0..CALIBRATION_LOOPS {
        // 10 nops, the counter's subtract and the branch: 12 instructions an iteration
        // (`llvm-objdump -d` of the release build; tools/fw_budget.sh checks it).
        cortex_m::asm::nop();
        cortex_m::asm::nop();
        cortex_m::asm::nop();
        cortex_m::asm::nop();
        cortex_m::asm::nop();
        cortex_m::asm::nop();
        cortex_m::asm::nop();
        cortex_m::asm::nop();
        cortex_m::asm::nop();
        cortex_m::asm::nop();
    }
}

fn config() -> UnitConfig {
    let mut sequence = heapless::Vec::new();
    for (v1, c, v2) in [
        (LineState::High, LineState::Low, LineState::Low),
        (LineState::High, LineState::High, LineState::Low),
        (LineState::Low, LineState::High, LineState::Low),
    ] {
        let _ = sequence.push(LineStates { v1, c, v2 });
    }
    UnitConfig {
        p0_pa: [20_000; 3],
        pressure_limit_pa: 40_000,
        sample_rate_hz: RATE_HZ,
        channel_mask: ChannelMask::ALL,
        samples_per_batch: 48,
        sequence,
        step_period_us: 50_000,
        heartbeat_timeout_ms: 0,
    }
}

#[entry]
fn main() -> ! {
    hw::init();
    let mut uart = Uart;
    let Some(mut cp) = cortex_m::Peripherals::take() else {
        loop {
            cortex_m::asm::wfi();
        }
    };
    cp.SYST.set_clock_source(SystClkSource::Core);
    cp.SYST.set_reload(0x00FF_FFFF);
    cp.SYST.clear_current();
    cp.SYST.enable_counter();
    cp.DCB.enable_trace();
    cp.DWT.enable_cycle_counter();
    let dwt_before = DWT::cycle_count();
    let mut ticks = Ticks {
        last: SYST::get_current(),
        total: 0,
    };

    let t0 = ticks.now();
    calibration_loop();
    let calibration_ticks = ticks.now() - t0;

    let identity = UnitIdentity::reference(RATE_HZ);
    let Ok(mut core) = UnitCore::new(identity, UnitMicros(1_000)) else {
        let _ = writeln!(uart, "budget: bad identity");
        loop {
            cortex_m::asm::wfi();
        }
    };
    let mut board = Bench { k: 0 };
    let mut tx: Tx<{ 4 * MAX_FRAME_SIZE }> = Tx::new();
    let mut held: heapless::Vec<UnitMsg, 8> = heapless::Vec::new();
    let mut t = 2_000u64;
    core.on_message(
        UnitMicros(t),
        &HostMsg::Configure(config()),
        &mut board,
        &mut |m| tx.push(UnitMicros(t), &m),
    );
    core.on_message(
        UnitMicros(t),
        &HostMsg::Start {
            start: StartTime::Now,
        },
        &mut board,
        &mut |m| tx.push(UnitMicros(t), &m),
    );
    tx.consume(usize::MAX);

    let (mut advance_ticks, mut encode_ticks, mut most_ticks) = (0u64, 0u64, 0u64);
    let (mut batches, mut bytes) = (0u64, 0u64);
    for _ in 1..SAMPLES {
        t += PERIOD_US;
        let a = ticks.now();
        core.advance(UnitMicros(t), &mut board, &mut |m| {
            let _ = held.push(m);
        });
        let b = ticks.now();
        for m in held.iter() {
            if matches!(m, UnitMsg::SampleBatch(_)) {
                batches += 1;
            }
            tx.push(UnitMicros(t), m);
        }
        let c = ticks.now();
        held.clear();
        loop {
            let n = tx.contiguous().len();
            if n == 0 {
                break;
            }
            bytes += n as u64;
            tx.consume(n);
        }
        advance_ticks += b - a;
        encode_ticks += c - b;
        most_ticks = most_ticks.max(c - a);
    }
    let dwt_after = DWT::cycle_count();

    // Instructions = ticks · instructions per calibration loop · loops / calibration ticks.
    let per_instruction = |x: u64| {
        x * u64::from(INSTRUCTIONS_PER_LOOP) * u64::from(CALIBRATION_LOOPS)
            / calibration_ticks.max(1)
    };
    let n = SAMPLES - 1;
    let _ = writeln!(
        uart,
        "budget: calibration {calibration_ticks} ticks for {CALIBRATION_LOOPS} loops of {INSTRUCTIONS_PER_LOOP} instructions"
    );
    let _ = writeln!(
        uart,
        "budget: {n} samples at {RATE_HZ} Hz x 5 channels, {batches} batches of 48, {bytes} frame bytes"
    );
    let _ = writeln!(
        uart,
        "budget: instructions per sample: advance {}, encoding {}, total {}; most in one sample period {}",
        per_instruction(advance_ticks) / n,
        per_instruction(encode_ticks) / n,
        per_instruction(advance_ticks + encode_ticks) / n,
        per_instruction(most_ticks),
    );
    let _ = writeln!(
        uart,
        "budget: DWT cycle counter {}",
        if dwt_after == dwt_before {
            "does not advance (not emulated)"
        } else {
            "advances"
        }
    );
    let _ = writeln!(uart, "budget: done");
    loop {
        cortex_m::asm::wfi();
    }
}

#[panic_handler]
fn panic(_: &core::panic::PanicInfo) -> ! {
    let _ = writeln!(Uart, "budget: panic");
    loop {
        cortex_m::asm::nop();
    }
}
