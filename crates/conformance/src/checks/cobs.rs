//! The COBS block boundary (firmware-protocol/README.md, "Serial framing", step 3): frames
//! whose body (payload + CRC) holds a run of exactly 254 non-zero bytes, the full block
//! with code 0xFF and no implied zero after it, and runs of 253 and 255 around it.
//!
//! The unit's data decide where the zero bytes of a SampleBatch are, so no Configure can
//! force a run length. With one channel whose counts have no zero byte, a batch with
//! sequence 1 … 127 has no zero byte in its payload at all (postcard: tag 1, varints that
//! are never 0, the counts), and its body is one run of `9 + len(t_first) + len(period) +
//! 2n` bytes (n samples, the CRC included), unless the CRC holds a zero; batch 0's
//! sequence is a zero byte, after which the body's tail is one run of `2n + 7` bytes. The
//! check plans the batch sizes (and the sample period's varint length, which sets the
//! parity) that give each target run from the unit's clock, runs them, and then computes
//! the runs of every batch that arrived; it tries once more for a target it did not see.
//! A batch that does not arrive (a sequence gap, a frame the host's decoder dropped) fails
//! the check; the row says which run lengths it observed.

use std::collections::BTreeMap;

use firmware_protocol::{
    Capabilities, ChannelMask, CommandKind, FrameBuf, HostMsg, LineStates, SampleBatch, StartTime,
    UnitConfig, UnitMsg, MAX_BATCH_COUNTS,
};

use super::{base_config, enter, Duration, Setup};
use crate::{show_answer, Driver, RawTx, Want};
use pumpbench_runtime::link::{
    raw::{cobs_decode, nonzero_runs},
    LinkError, MsgTx,
};

/// The run lengths the check looks for.
const TARGETS: [usize; 3] = [253, 254, 255];

/// Bytes of `v` as a postcard varint.
fn varint_len(v: u64) -> usize {
    ((64 - v.leading_zeros()).max(1) as usize).div_ceil(7)
}

/// One run to make: a configuration and how many batches to wait for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct Plan {
    sample_rate_hz: u32,
    samples_per_batch: u16,
    /// Which batch holds the run: any batch with sequence ≥ 1 (whole body) or batch 0 (its tail).
    whole_body: bool,
}

/// The sample period of a rate (the spec: `round(1e6 / rate)`), µs.
fn period_us(rate_hz: u32) -> u64 {
    let rate = u64::from(rate_hz.max(1));
    (1_000_000 + rate / 2) / rate
}

/// The plan that gives a run of `target` bytes at unit time ~`t_us`, if any: a whole-body
/// run at the fastest rate whose period's varint gives the right parity, else batch 0's
/// tail (odd targets only).
fn plan_for(target: usize, t_us: u64, caps: &Capabilities, rate_cap_hz: u32) -> Option<Plan> {
    let max = caps.max_sample_rate_hz.min(rate_cap_hz).max(1);
    let mut rates = [max.min(10_000), max.min(2_000), max.min(50)].to_vec();
    rates.dedup();
    let lt = varint_len(t_us);
    let fits = |n: usize| (64..=MAX_BATCH_COUNTS).contains(&n);
    for &rate in &rates {
        // tag 1, t_first, period, sequence 1, channel_count 1, length 2, CRC 4.
        let fixed = 9 + lt + varint_len(period_us(rate));
        if let Some(twice_n) = target.checked_sub(fixed).filter(|v| v % 2 == 0) {
            if fits(twice_n / 2) {
                return Some(Plan {
                    sample_rate_hz: rate,
                    samples_per_batch: (twice_n / 2) as u16,
                    whole_body: true,
                });
            }
        }
    }
    let twice_n = target.checked_sub(7).filter(|v| v % 2 == 0)?;
    fits(twice_n / 2).then_some(Plan {
        sample_rate_hz: *rates.first()?,
        samples_per_batch: (twice_n / 2) as u16,
        whole_body: false,
    })
}

/// The maximal runs of non-zero bytes in the body of `batch`'s frame, each with whether a
/// zero byte follows it (false: it ends the body).
fn runs_of(batch: &SampleBatch) -> Vec<(usize, bool)> {
    let Ok(frame) = FrameBuf::encode(&UnitMsg::SampleBatch(batch.clone())) else {
        return Vec::new();
    };
    let wire = frame.as_bytes();
    let body = wire
        .get(1..wire.len().saturating_sub(1))
        .and_then(cobs_decode)
        .unwrap_or_default();
    let runs = nonzero_runs(&body);
    let last = runs.len().saturating_sub(1);
    runs.into_iter()
        .enumerate()
        .map(|(i, r)| (r, i < last))
        .collect()
}

/// Runs of 253, 254 and 255 bytes in SampleBatch frames: every batch arrives.
pub(super) async fn blocks_around_254<T: MsgTx<HostMsg> + RawTx>(
    d: &mut Driver<'_, T>,
    caps: &Capabilities,
) -> Result<(), LinkError> {
    let id = "frames.cobs_254";
    let what = "1 channel, batch sizes planned so that a SampleBatch body holds a run of 253, 254 (the full COBS block, code 0xFF) and 255 non-zero bytes";
    let expected = "every batch arrives (sequence 0, 1, … without a gap; no frame dropped by the host's decoder); the 254-byte run observed";
    if !d.tx.raw_supported() {
        d.skip(id, what, expected, "COBS is the serial framing only");
        d.skip(
            TRAILING_ID,
            TRAILING_WHAT,
            TRAILING_EXPECTED,
            "COBS is the serial framing only",
        );
        return Ok(());
    }
    // (run length) → (batches with it ending the body, with a zero after it)
    let mut seen: BTreeMap<usize, (u32, u32)> = BTreeMap::new();
    let mut problems: Vec<String> = Vec::new();
    let mut ran: Vec<String> = Vec::new();
    // Lowered when the unit reports Fault{AdcOverrun}: its link does not carry the rate.
    let mut rate_cap_hz = u32::MAX;
    for _attempt in 0..3 {
        let missing: Vec<usize> = TARGETS
            .into_iter()
            .filter(|t| !seen.contains_key(t))
            .collect();
        if missing.is_empty() || !problems.is_empty() {
            break;
        }
        for target in missing {
            if seen.contains_key(&target) {
                continue; // an earlier plan's batches had it
            }
            // The clock before each plan: t_first's varint length sets the body's length.
            let Some(status) = d.heartbeat().await? else {
                problems.push("no Status to read the unit clock from".into());
                break;
            };
            // Batches start ~0.3 s from now (Configure, Start).
            let Some(plan) = plan_for(target, status.t_unit.0 + 300_000, caps, rate_cap_hz) else {
                ran.push(format!("no plan for a {target}-byte run"));
                continue;
            };
            match run_plan(d, caps, plan, &mut seen, &mut ran).await? {
                PlanEnd::Done => {}
                PlanEnd::Overrun if rate_cap_hz > 2_000 => {
                    // Not the encoder: the link. Again (next attempt) at ≤ 2 kHz.
                    rate_cap_hz = 2_000;
                    break;
                }
                PlanEnd::Overrun => {
                    problems.push(format!(
                        "Fault{{AdcOverrun}} at {} Hz × 1 channel",
                        plan.sample_rate_hz
                    ));
                    break;
                }
                PlanEnd::Failed(e) => {
                    problems.push(e);
                    break;
                }
            }
        }
    }
    let tally = TARGETS
        .iter()
        .map(|t| match seen.get(t) {
            Some((end, zero)) => format!(
                "{t}: {} batches ({end} ending the frame, {zero} before a zero)",
                end + zero
            ),
            None => format!("{t}: not observed"),
        })
        .collect::<Vec<_>>()
        .join("; ");
    let observed = format!(
        "{}{tally} [{}]",
        if problems.is_empty() {
            String::new()
        } else {
            format!("{}; ", problems.join("; "))
        },
        ran.join(", ")
    );
    if problems.is_empty() && !seen.contains_key(&254) {
        d.skip(
            id,
            what,
            expected,
            format!("the 254-byte run was not observed (the counts or CRCs held zero bytes): {observed}"),
        );
    } else {
        d.record(id, what, expected, observed, problems.is_empty());
    }
    let _ = d.request(&HostMsg::Stop).await?;
    d.log.clear();
    no_trailing_code(d, seen.get(&254).map_or(0, |e| e.0));
    Ok(())
}

const TRAILING_ID: &str = "frames.no_trailing_01";
const TRAILING_WHAT: &str = "the bytes on the wire of every frame so far, among them the SampleBatch frames of frames.cobs_254 whose body ends with a full 254-byte block";
const TRAILING_EXPECTED: &str = "no 0x01 code byte after a final 0xFF block (the encoded body is n + n/254 bytes; such a frame still decodes, so only the wire shows it)";

/// The encoder must not append a `0x01` after a final full block: the host's frame
/// decoder counts frames that do ([`pumpbench_runtime::link::LinkStats`]'s
/// `trailing_code_frames`, from the raw body before decoding). `ending_full` is how many
/// batches of [`blocks_around_254`] ended with a full block (where the rule applies).
fn no_trailing_code<T: MsgTx<HostMsg> + RawTx>(d: &mut Driver<'_, T>, ending_full: u32) {
    let bad = d.link_stats.trailing_code_frames;
    if bad > 0 {
        d.record(
            TRAILING_ID,
            TRAILING_WHAT,
            TRAILING_EXPECTED,
            format!("{bad} frames ended with the trailing 0x01 ({ending_full} batches of frames.cobs_254 ended with a full block)"),
            false,
        );
    } else if ending_full == 0 {
        d.skip(
            TRAILING_ID,
            TRAILING_WHAT,
            TRAILING_EXPECTED,
            "no frame body ended with a full block (frames.cobs_254 saw no 254-byte run ending a frame)",
        );
    } else {
        d.record(
            TRAILING_ID,
            TRAILING_WHAT,
            TRAILING_EXPECTED,
            format!("{ending_full} batches ended with a full block, none with a trailing 0x01"),
            true,
        );
    }
}

/// Configures and runs one plan, adds the runs of every batch to `seen`; `Err` names a
/// lost batch or a refused command.
async fn run_plan<T: MsgTx<HostMsg> + RawTx>(
    d: &mut Driver<'_, T>,
    caps: &Capabilities,
    plan: Plan,
    seen: &mut BTreeMap<usize, (u32, u32)>,
    ran: &mut Vec<String>,
) -> Result<PlanEnd, LinkError> {
    let mut config: UnitConfig = base_config(caps, 0);
    config.channel_mask = ChannelMask(1);
    config.sample_rate_hz = plan.sample_rate_hz;
    config.samples_per_batch = plan.samples_per_batch;
    // Vented throughout: no flow, the sensor's counts steady.
    config.sequence.clear();
    let _ = config.sequence.push(LineStates::VENTED);
    let label = format!(
        "{} Hz × {} samples",
        plan.sample_rate_hz, plan.samples_per_batch
    );
    if let Err(e) = enter(d, Setup::Configured, &config).await? {
        return Ok(PlanEnd::Failed(format!("{label}: {e}")));
    }
    d.log.clear();
    let dropped = |s: &pumpbench_runtime::link::LinkStats| s.crc_errors + s.decode_errors;
    let before = dropped(&d.link_stats);
    let got = d
        .request(&HostMsg::Start {
            start: StartTime::Now,
        })
        .await?;
    if !Want::Ack(CommandKind::Start).matches(got.as_ref()) {
        return Ok(PlanEnd::Failed(format!(
            "{label}: Start: {}",
            show_answer(got.as_ref())
        )));
    }
    let batch_s = f64::from(plan.samples_per_batch) * period_us(plan.sample_rate_hz) as f64 / 1e6;
    // Whole-body runs: a few batches (a CRC may hold a zero); slow plans wait for fewer.
    let batches_wanted = match (plan.whole_body, batch_s < 0.1) {
        (true, true) => 4.0,
        (true, false) => 2.0,
        (false, _) => 1.0,
    };
    d.listen(Duration::from_secs_f64(
        batch_s * (batches_wanted + 0.5) + 0.1,
    ))
    .await?;
    let _ = d.request(&HostMsg::Stop).await?;
    d.listen(Duration::from_millis(50)).await?;
    // A message after everything of the run: the counters then include its last frame.
    let _ = d.heartbeat().await?;
    let lost_frames = dropped(&d.link_stats).saturating_sub(before);
    let overrun = d.log.iter().any(|r| {
        matches!(
            r.msg,
            UnitMsg::Fault {
                code: firmware_protocol::FaultCode::AdcOverrun,
                ..
            }
        )
    });
    if overrun {
        ran.push(format!("{label}: Fault{{AdcOverrun}} (the link is slower)"));
        return Ok(PlanEnd::Overrun);
    }
    let batches = super::batches(&d.log);
    ran.push(format!("{label}: {} batches", batches.len()));
    for (i, b) in batches.iter().enumerate() {
        if b.sequence != i as u32 {
            return Ok(PlanEnd::Failed(format!(
                "{label}: batch {i} missing (the next to arrive has sequence {}), {lost_frames} frames dropped by the host's decoder",
                b.sequence
            )));
        }
        for (run, zero_after) in runs_of(b) {
            if TARGETS.contains(&run) {
                let e = seen.entry(run).or_default();
                if zero_after {
                    e.1 += 1;
                } else {
                    e.0 += 1;
                }
            }
        }
    }
    if lost_frames > 0 {
        return Ok(PlanEnd::Failed(format!(
            "{label}: {lost_frames} frames dropped by the host's decoder"
        )));
    }
    if batches.is_empty() {
        return Ok(PlanEnd::Failed(format!(
            "{label}: no batch in {:.0} ms",
            1e3 * batch_s * (batches_wanted + 0.5) + 100.0
        )));
    }
    Ok(PlanEnd::Done)
}

/// How one plan ended.
#[derive(Debug, Clone, PartialEq, Eq)]
enum PlanEnd {
    /// Every batch arrived.
    Done,
    /// The unit reported Fault{AdcOverrun}: it could not send at this rate.
    Overrun,
    /// A batch was lost or a command refused.
    Failed(String),
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A unit on a link of `link_bytes_per_s` (the unit core a firmware runs, on tokio's
    /// paused clock): a batch that the link cannot carry yet is dropped and reported as
    /// `Fault{AdcOverrun}` before the next message that fits, as the reference firmware's
    /// transmit ring does. Answers always go out.
    async fn slow_unit(
        stream: tokio::io::DuplexStream,
        link_bytes_per_s: f64,
        max_sample_rate_hz: u32,
    ) {
        use firmware_protocol::{FaultCode, UnitMicros};
        use pumpbench_runtime::link::{split_stream, MsgRx};
        use pumpbench_unit_core::{Board, Counts, UnitCore, UnitIdentity};
        use tokio::time::Instant;

        struct Steady;
        impl Board for Steady {
            fn set_lines(&mut self, due: UnitMicros, _: LineStates) -> UnitMicros {
                due
            }
            fn sample(&mut self, _: UnitMicros) -> Counts {
                // No zero byte in any count, line channels at mid-scale.
                [0x0733, 0x0735, 2048, 2048, 2048]
            }
        }
        let identity = UnitIdentity::reference(max_sample_rate_hz);
        let start = Instant::now();
        let clock = move || UnitMicros(1_000 + start.elapsed().as_micros() as u64);
        let Ok(mut core) = UnitCore::new(identity, clock()) else {
            return;
        };
        let (mut tx, mut rx) = split_stream::<_, UnitMsg, HostMsg>(stream);
        // The receiver in its own task (recv is not promised to be cancel safe).
        let (in_tx, mut inbox) = tokio::sync::mpsc::channel(64);
        tokio::spawn(async move {
            while let Ok(m) = rx.recv().await {
                if in_tx.send(m).await.is_err() {
                    break;
                }
            }
        });
        let burst = firmware_protocol::MAX_FRAME_SIZE as f64;
        let (mut tokens, mut last_us, mut lost) = (burst, clock().0, 0u8);
        loop {
            let due = core
                .next_event_due()
                .map(|t| start + std::time::Duration::from_micros(t.0.saturating_sub(1_000)));
            let mut out = Vec::new();
            tokio::select! {
                msg = inbox.recv() => match msg {
                    Some(m) => core.on_message(clock(), &m, &mut Steady, &mut |u| out.push(u)),
                    None => return,
                },
                () = async {
                    match due {
                        Some(at) => tokio::time::sleep_until(at).await,
                        None => std::future::pending().await,
                    }
                } => core.advance(clock(), &mut Steady, &mut |u| out.push(u)),
            }
            let now = clock();
            tokens = (tokens + (now.0 - last_us) as f64 * link_bytes_per_s / 1e6).min(burst);
            last_us = now.0;
            for m in out {
                let bytes = FrameBuf::encode(&m).map_or(0, |f| f.as_bytes().len()) as f64;
                if matches!(m, UnitMsg::SampleBatch(_)) {
                    if tokens < bytes {
                        lost = lost.saturating_add(1);
                        continue;
                    }
                    tokens -= bytes;
                }
                if lost > 0 {
                    let fault = UnitMsg::Fault {
                        t_unit_us: now,
                        code: FaultCode::AdcOverrun,
                        detail: lost,
                    };
                    lost = 0;
                    if tx.send(&fault).await.is_err() {
                        return;
                    }
                }
                if tx.send(&m).await.is_err() {
                    return;
                }
            }
        }
    }

    /// Runs frames.cobs_254 (and frames.no_trailing_01) against [`slow_unit`].
    async fn cobs_rows_against_a_slow_unit(link_bytes_per_s: f64) -> Vec<crate::Check> {
        use pumpbench_runtime::link::{split_stream, MsgRx};
        let (host, unit) = tokio::io::duplex(8 * firmware_protocol::MAX_FRAME_SIZE);
        let served = tokio::spawn(slow_unit(unit, link_bytes_per_s, 10_000));
        let (mut tx, mut rx) = split_stream::<_, HostMsg, UnitMsg>(host);
        let (in_tx, mut inbox) = tokio::sync::mpsc::channel(crate::INBOX_DEPTH);
        tokio::spawn(async move {
            loop {
                let received = rx.recv().await.map(|m| (m, rx.stats()));
                let end = received.is_err();
                if in_tx.send(received).await.is_err() || end {
                    break;
                }
            }
        });
        let mut d = Driver::new(&mut tx, &mut inbox);
        let caps = pumpbench_unit_core::UnitIdentity::reference(10_000).capabilities;
        blocks_around_254(&mut d, &caps)
            .await
            .expect("the link stays up");
        let checks = d.checks.clone();
        served.abort();
        checks
    }

    fn row<'c>(checks: &'c [crate::Check], id: &str) -> &'c crate::Check {
        checks
            .iter()
            .find(|c| c.id == id)
            .unwrap_or_else(|| panic!("no {id} in {checks:?}"))
    }

    /// A unit whose link carries 2 kHz × 1 channel but not 10 kHz reports
    /// Fault{AdcOverrun} at 10 kHz: the check tries again at ≤ 2 kHz and passes there (a
    /// slow link is not an encoder fault). A unit that overruns at 2 kHz too fails.
    #[tokio::test(start_paused = true)]
    async fn an_overrun_at_10_khz_is_retried_at_2_khz_and_an_overrun_there_fails() {
        // 10 kHz × 1 channel needs ~21 kB/s of frames, 2 kHz ~4.2 kB/s.
        let checks = cobs_rows_against_a_slow_unit(10_000.0).await;
        let cobs = row(&checks, "frames.cobs_254");
        assert_eq!(cobs.verdict, crate::Verdict::Pass, "{cobs:?}");
        assert!(
            cobs.observed.contains("AdcOverrun") && cobs.observed.contains("2000 Hz"),
            "{}",
            cobs.observed
        );
        assert_eq!(
            row(&checks, "frames.no_trailing_01").verdict,
            crate::Verdict::Pass
        );

        let checks = cobs_rows_against_a_slow_unit(300.0).await;
        let cobs = row(&checks, "frames.cobs_254");
        assert_eq!(cobs.verdict, crate::Verdict::Fail, "{cobs:?}");
        assert!(
            cobs.observed.contains("Fault{AdcOverrun} at 2000 Hz"),
            "{}",
            cobs.observed
        );
    }

    #[test]
    fn varint_lengths() {
        assert_eq!(varint_len(0), 1);
        assert_eq!(varint_len(127), 1);
        assert_eq!(varint_len(128), 2);
        assert_eq!(varint_len((1 << 21) - 1), 3);
        assert_eq!(varint_len(1 << 21), 4);
        assert_eq!(varint_len(u64::MAX), 10);
    }

    /// The plans give the runs they promise: batches built as a unit would send them
    /// (steady counts without a zero byte) have a run of each target length.
    #[test]
    fn plans_give_the_target_runs() {
        use firmware_protocol::{SampleCounts, UnitMicros};
        let caps = super::super::FALLBACK_CAPS;
        for max_rate in [20_000u32, 10_000, 2_000, 1_000] {
            let caps = Capabilities {
                max_sample_rate_hz: max_rate,
                ..caps
            };
            for t in [300_000u64, 3_000_000, 300_000_000] {
                for target in TARGETS {
                    let Some(plan) = plan_for(target, t, &caps, u32::MAX) else {
                        // Only an even target can lack a plan (no tail run), and only
                        // when no rate gives the parity.
                        assert_eq!(target % 2, 0, "rate {max_rate}, t {t}");
                        continue;
                    };
                    assert!(plan.sample_rate_hz <= max_rate);
                    let n = usize::from(plan.samples_per_batch);
                    let counts = SampleCounts::from_slice(&vec![0x0733; n]).unwrap();
                    // A CRC can hold a zero: most of 19 batches have the run.
                    let hits = (1..20u32)
                        .filter(|&seq| {
                            let b = SampleBatch {
                                t_first_us: UnitMicros(t),
                                sample_period_us: period_us(plan.sample_rate_hz) as u32,
                                sequence: if plan.whole_body { seq } else { 0 },
                                channel_count: 1,
                                counts: counts.clone(),
                            };
                            let b = SampleBatch {
                                t_first_us: UnitMicros(t + u64::from(seq)),
                                ..b
                            };
                            runs_of(&b).iter().any(|&(r, _)| r == target)
                        })
                        .count();
                    assert!(hits >= 15, "{plan:?} for {target} at t {t}: {hits} of 19");
                }
            }
        }
        // With a 10 kHz unit every target has a plan.
        let caps = Capabilities {
            max_sample_rate_hz: 10_000,
            ..caps
        };
        for t in [300_000u64, 3_000_000, 300_000_000] {
            assert!(
                TARGETS
                    .iter()
                    .all(|&x| plan_for(x, t, &caps, u32::MAX).is_some()),
                "t {t}"
            );
            // Capped at 2 kHz (a slow link): still a plan for every target.
            assert!(
                TARGETS
                    .iter()
                    .all(|&x| plan_for(x, t, &caps, 2_000).is_some()),
                "t {t}"
            );
        }
    }
}
