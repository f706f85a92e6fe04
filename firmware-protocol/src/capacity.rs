//! Link capacity: how many bytes (serial) or frames (CAN) per second a
//! sampling configuration needs, so a host can refuse a configuration the
//! link cannot carry.
//!
//! Serial figures use worst-case varint sizes for the batch header, so they
//! are upper bounds. CAN figures use the worst-case classic-frame length
//! [`CAN_WORST_CASE_BITS_PER_FRAME`].

use crate::{can::can_frames_per_batch, serial::framing_overhead};

/// Worst-case postcard size of a `UnitMsg::SampleBatch` header: variant tag
/// (1) + `t_first_us` (10) + `sample_period_us` (5) + `sequence` (5) +
/// `channel_count` (1) + byte-string length (2).
pub const SERIAL_BATCH_HEADER_MAX: usize = 1 + 10 + 5 + 5 + 1 + 2;

/// Bits of one UART character in 8N1 (start + 8 data + stop).
pub const UART_BITS_PER_BYTE_8N1: u32 = 10;

/// Worst-case bits on the bus of one classic CAN 2.0A data frame with 8 data
/// bytes: 111 bits of frame (SOF 1, id 11, RTR 1, IDE 1, r0 1, DLC 4, data 64,
/// CRC 15, CRC delimiter 1, ACK 2, EOF 7, intermission 3) plus 24 worst-case
/// stuff bits over the 98 stuffed bits (SOF … CRC).
pub const CAN_WORST_CASE_BITS_PER_FRAME: u32 = 135;

/// Bytes per second an 8N1 UART carries at `baud` (921,600 baud → 92,160 B/s).
pub const fn serial_link_bytes_per_s(baud: u32) -> u32 {
    baud / UART_BITS_PER_BYTE_8N1
}

/// Frames per second a classic CAN bus carries at `bitrate_bps` in the worst
/// case (1 Mbit/s → 7,407 frames/s).
pub const fn can_link_frames_per_s(bitrate_bps: u32) -> u32 {
    bitrate_bps / CAN_WORST_CASE_BITS_PER_FRAME
}

/// Upper bound of the wire bytes of one serial SampleBatch frame with
/// `channel_count × samples_per_batch` counts (framing included).
pub const fn serial_batch_frame_bytes(channel_count: u8, samples_per_batch: u16) -> usize {
    let payload =
        SERIAL_BATCH_HEADER_MAX + 2 * (channel_count as usize) * (samples_per_batch as usize);
    payload + framing_overhead(payload)
}

/// Batches per second (rounded up) for a per-channel `sample_rate_hz`.
const fn batches_per_s(sample_rate_hz: u32, samples_per_batch: u16) -> u64 {
    if samples_per_batch == 0 {
        return 0;
    }
    (sample_rate_hz as u64).div_ceil(samples_per_batch as u64)
}

/// Serial wire bytes per second needed to stream samples (framing included,
/// rounded up).
pub const fn serial_bytes_per_s(
    channel_count: u8,
    sample_rate_hz: u32,
    samples_per_batch: u16,
) -> u64 {
    batches_per_s(sample_rate_hz, samples_per_batch)
        * serial_batch_frame_bytes(channel_count, samples_per_batch) as u64
}

/// CAN frames per second needed to stream samples (rounded up).
pub const fn can_frames_per_s(
    channel_count: u8,
    sample_rate_hz: u32,
    samples_per_batch: u16,
) -> u64 {
    batches_per_s(sample_rate_hz, samples_per_batch)
        * can_frames_per_batch(channel_count as usize * samples_per_batch as usize) as u64
}

/// Fraction (0–1+) of the serial link's capacity used by sample traffic.
pub fn serial_load(
    channel_count: u8,
    sample_rate_hz: u32,
    samples_per_batch: u16,
    baud: u32,
) -> f64 {
    serial_bytes_per_s(channel_count, sample_rate_hz, samples_per_batch) as f64
        / f64::from(serial_link_bytes_per_s(baud).max(1))
}

/// Fraction (0–1+) of the CAN bus's worst-case capacity used by sample
/// traffic.
pub fn can_load(
    channel_count: u8,
    sample_rate_hz: u32,
    samples_per_batch: u16,
    bitrate_bps: u32,
) -> f64 {
    can_frames_per_s(channel_count, sample_rate_hz, samples_per_batch) as f64
        / f64::from(can_link_frames_per_s(bitrate_bps).max(1))
}

/// Highest per-channel sample rate (Hz) whose sample traffic fits in
/// `max_load` (e.g. 0.8) of a serial link.
pub fn serial_max_sample_rate_hz(
    channel_count: u8,
    samples_per_batch: u16,
    baud: u32,
    max_load: f64,
) -> u32 {
    let budget = f64::from(serial_link_bytes_per_s(baud)) * max_load;
    let per_batch = serial_batch_frame_bytes(channel_count, samples_per_batch) as f64;
    (budget / per_batch * f64::from(samples_per_batch)) as u32
}

/// Highest per-channel sample rate (Hz) whose sample traffic fits in
/// `max_load` of a CAN bus.
pub fn can_max_sample_rate_hz(
    channel_count: u8,
    samples_per_batch: u16,
    bitrate_bps: u32,
    max_load: f64,
) -> u32 {
    let budget = f64::from(can_link_frames_per_s(bitrate_bps)) * max_load;
    let per_batch =
        can_frames_per_batch(usize::from(channel_count) * usize::from(samples_per_batch)) as f64;
    (budget / per_batch * f64::from(samples_per_batch)) as u32
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn link_figures() {
        assert_eq!(serial_link_bytes_per_s(921_600), 92_160);
        assert_eq!(can_link_frames_per_s(1_000_000), 7_407);
    }

    #[test]
    fn serial_bound_is_an_upper_bound() {
        // 5 ch × 48 samples = 480 count bytes + 24 header + 4 CRC + 2 COBS + 2 delimiters.
        assert_eq!(serial_batch_frame_bytes(5, 48), 480 + 24 + 4 + 2 + 2);
        assert_eq!(serial_bytes_per_s(5, 1000, 48), 21 * 512);
    }
}
