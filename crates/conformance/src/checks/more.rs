//! Checks of rules that need long frames, several faults at once, a Configure that breaks
//! two rules at once, and the order between messages (firmware-protocol/README.md,
//! "Answers", "Frames the unit cannot use", "Sampling", "Serial framing").

use firmware_protocol::{
    Capabilities, CommandKind, FaultCode, HostMsg, LineState, LineStates, NackReason, RunState,
    StartTime, UnitMsg, MAX_BATCH_COUNTS,
};

use super::{
    base_config, enter, frame_for_payload, frame_with_crc, payload_of, Duration, Setup, FAULT_WAIT,
};
use crate::{show, show_answer, Driver, RawTx, Want};
use pumpbench_runtime::link::{LinkError, MsgTx};

/// Every check of this module, in order.
pub(super) async fn run<T: MsgTx<HostMsg> + RawTx>(
    d: &mut Driver<'_, T>,
    caps: &Capabilities,
) -> Result<(), LinkError> {
    busy_first(d, caps).await?;
    long_batches(d, caps).await?;
    super::cobs::blocks_around_254(d, caps).await?;
    several_faults(d, caps).await?;
    answers_in_arrival_order(d, caps).await?;
    vent_while_running(d, caps).await?;
    Ok(())
}

/// While Running, a Configure that is also invalid is answered Busy (the first reason).
async fn busy_first<T: MsgTx<HostMsg> + RawTx>(
    d: &mut Driver<'_, T>,
    caps: &Capabilities,
) -> Result<(), LinkError> {
    let id = "config.order.busy_first";
    let what = "while Running: a Configure with step_period_us 0 and p0 above its limit";
    let want = Want::Nack(CommandKind::Configure, NackReason::Busy);
    let base = base_config(caps, 0);
    if let Err(e) = enter(d, Setup::Running, &base).await? {
        d.record(id, what, format!("{want}"), e, false);
        return Ok(());
    }
    let mut bad = base.clone();
    bad.step_period_us = 0;
    bad.p0_pa[0] = bad.pressure_limit_pa.saturating_add(1);
    let got = d.request(&HostMsg::Configure(bad)).await?;
    let state = d.heartbeat().await?;
    d.record(
        id,
        what,
        format!("{want} (Busy, then InvalidConfig, then PressureLimit); still Running"),
        format!(
            "{}; {}",
            show_answer(got.as_ref()),
            state.map_or("no Status".into(), |s| format!("{:?}", s.state))
        ),
        want.matches(got.as_ref()) && state.is_some_and(|s| s.state == RunState::Running),
    );
    let _ = d.request(&HostMsg::Stop).await?;
    d.log.clear();
    Ok(())
}

/// Batches of channels × samples_per_batch = 240 counts: frames of ~500 bytes, whose
/// COBS encoding spans more than one 254-byte block.
async fn long_batches<T: MsgTx<HostMsg> + RawTx>(
    d: &mut Driver<'_, T>,
    caps: &Capabilities,
) -> Result<(), LinkError> {
    let id = "sampling.long_frames";
    let mut config = base_config(caps, 0);
    let channels = usize::from(config.channel_mask.channel_count().max(1));
    config.samples_per_batch = (MAX_BATCH_COUNTS / channels) as u16;
    let counts = channels * usize::from(config.samples_per_batch);
    let what = format!(
        "{channels} channels × {} samples per batch at {} Hz for 0.6 s (frames of ~{} bytes, over the 254-byte COBS block)",
        config.samples_per_batch,
        config.sample_rate_hz,
        2 * counts + 20
    );
    let batch_s = f64::from(config.samples_per_batch) / f64::from(config.sample_rate_hz.max(1));
    let listen_s = 0.6f64.max(4.0 * batch_s);
    let want_full = ((listen_s / batch_s).floor() as usize)
        .saturating_sub(2)
        .max(1);
    let expected = format!(
        "at least {want_full} batches of {counts} counts in 0 … 2^adc_bits − 1, sequence 0, 1, … without a gap, contiguous t_first_us"
    );
    if let Err(e) = enter(d, Setup::Configured, &config).await? {
        d.record(id, what, expected, e, false);
        return Ok(());
    }
    d.log.clear();
    let got = d
        .request(&HostMsg::Start {
            start: StartTime::Now,
        })
        .await?;
    if !Want::Ack(CommandKind::Start).matches(got.as_ref()) {
        d.record(
            id,
            what,
            expected,
            format!("Start: {}", show_answer(got.as_ref())),
            false,
        );
        return Ok(());
    }
    d.listen(Duration::from_secs_f64(listen_s)).await?;
    let _ = d.request(&HostMsg::Stop).await?;
    d.listen(Duration::from_millis(50)).await?;
    let batches = super::batches(&d.log);
    let full: Vec<_> = batches
        .iter()
        .filter(|b| b.counts.len() == counts)
        .collect();
    let mut problems = Vec::new();
    if full.len() < want_full {
        problems.push(format!("{} full batches", full.len()));
    }
    let top = (1u32 << caps.adc_bits.clamp(1, 16)) - 1;
    if let Some(c) = batches
        .iter()
        .flat_map(|b| b.counts.as_slice())
        .find(|&&c| u32::from(c) > top)
    {
        problems.push(format!("count {c} above 2^adc_bits − 1 = {top}"));
    }
    for (i, b) in batches.iter().enumerate() {
        if b.sequence != i as u32 {
            problems.push(format!("batch {i} has sequence {}", b.sequence));
            break;
        }
    }
    for pair in batches.windows(2) {
        let samples = (pair[0].counts.len() / channels) as u64;
        let next = pair[0].t_first_us.0 + samples * u64::from(pair[0].sample_period_us);
        if pair[1].t_first_us.0 != next {
            problems.push(format!(
                "batch {} starts at {} µs, expected {next}",
                pair[1].sequence, pair[1].t_first_us.0
            ));
            break;
        }
    }
    let observed = if problems.is_empty() {
        format!(
            "{} batches ({} full), contiguous",
            batches.len(),
            full.len()
        )
    } else {
        problems.join("; ")
    };
    d.record(id, what, expected, observed, problems.is_empty());
    d.log.clear();
    Ok(())
}

/// A bad-CRC frame, a truncated frame and an unknown command back to back, then a
/// Heartbeat: two frame errors and one unknown command, all reported, nothing answered
/// but the Heartbeat.
async fn several_faults<T: MsgTx<HostMsg> + RawTx>(
    d: &mut Driver<'_, T>,
    caps: &Capabilities,
) -> Result<(), LinkError> {
    let id = "frames.several_faults";
    let what =
        "a bad-CRC frame, a truncated frame and a frame with tag 9, back to back, then a Heartbeat";
    let expected = "only the Heartbeat answered; Fault{FrameError} details adding up to 2; Fault{UnknownCommand, 9}";
    if !d.tx.raw_supported() {
        d.skip(id, what, expected, "needs a serial link");
        return Ok(());
    }
    if let Err(e) = enter(d, Setup::Configured, &base_config(caps, 0)).await? {
        d.record(id, what, expected, e, false);
        return Ok(());
    }
    // Let any earlier frame-error report age past the 100 ms rate limit.
    d.listen(FAULT_WAIT).await?;
    d.log.clear();
    let hb = payload_of(&HostMsg::Heartbeat { counter: 0x0BAD });
    let crc = firmware_protocol::serial::crc32(&hb);
    let mut bytes = frame_with_crc(&hb, crc ^ 0x0101_0101);
    let full = frame_for_payload(&payload_of(&HostMsg::Heartbeat { counter: 0x0BAE }));
    bytes.extend(full.get(..full.len() / 2).unwrap_or(&[]));
    bytes.push(0);
    bytes.extend(frame_for_payload(&[9]));
    d.send_raw(&bytes).await?;
    let status = d.heartbeat().await?;
    d.listen(FAULT_WAIT).await?;
    let mut frame_errors = 0u32;
    let mut unknown = Vec::new();
    let mut stray = Vec::new();
    for r in &d.log {
        match &r.msg {
            UnitMsg::Fault {
                code: FaultCode::FrameError,
                detail,
                ..
            } => frame_errors += u32::from(*detail),
            UnitMsg::Fault {
                code: FaultCode::UnknownCommand,
                detail,
                ..
            } => unknown.push(*detail),
            m if crate::is_answer(m) => stray.push(show(m)),
            _ => {}
        }
    }
    d.record(
        id,
        what,
        expected,
        format!(
            "Heartbeat {}; frame errors reported {frame_errors}; unknown commands {unknown:?}; other answers {stray:?}",
            if status.is_some() { "answered" } else { "not answered" }
        ),
        status.is_some() && frame_errors == 2 && unknown == [9] && stray.is_empty(),
    );
    d.log.clear();
    Ok(())
}

/// Heartbeat, SetLinesNow, Heartbeat sent back to back: answered in that order, the
/// StepEvent of the SetLinesNow after its Ack.
async fn answers_in_arrival_order<T: MsgTx<HostMsg> + RawTx>(
    d: &mut Driver<'_, T>,
    caps: &Capabilities,
) -> Result<(), LinkError> {
    let id = "order.answers";
    let what = "Heartbeat a, SetLinesNow{V1 High}, Heartbeat b without waiting in between";
    let expected =
        "Status a, Ack{SetLinesNow}, Status b in this order; the StepEvent(255) after the Ack";
    if let Err(e) = enter(d, Setup::Configured, &base_config(caps, 0)).await? {
        d.record(id, what, expected, e, false);
        return Ok(());
    }
    d.log.clear();
    let a = d.next_counter();
    let b = d.next_counter();
    let lines = LineStates {
        v1: LineState::High,
        c: LineState::Vented,
        v2: LineState::Vented,
    };
    d.send(&HostMsg::Heartbeat { counter: a }).await?;
    d.send(&HostMsg::SetLinesNow { lines }).await?;
    d.send(&HostMsg::Heartbeat { counter: b }).await?;
    d.wait_for(
        crate::ANSWER_TIMEOUT,
        |m| matches!(m, UnitMsg::Status { heartbeat_counter, .. } if *heartbeat_counter == b),
    )
    .await?;
    d.listen(Duration::from_millis(50)).await?;
    let seen: Vec<&str> = d
        .log
        .iter()
        .filter_map(|r| match &r.msg {
            UnitMsg::Status {
                heartbeat_counter, ..
            } if *heartbeat_counter == a => Some("Status a"),
            UnitMsg::Status {
                heartbeat_counter, ..
            } if *heartbeat_counter == b => Some("Status b"),
            UnitMsg::Ack {
                command: CommandKind::SetLinesNow,
            } => Some("Ack"),
            UnitMsg::StepEvent {
                step_index: 255,
                lines: l,
                ..
            } if *l == lines => Some("StepEvent"),
            m if crate::is_answer(m) => Some("other answer"),
            _ => None,
        })
        .collect();
    let answers: Vec<&str> = seen.iter().copied().filter(|s| *s != "StepEvent").collect();
    let ack_at = seen.iter().position(|s| *s == "Ack");
    let step_at = seen.iter().position(|s| *s == "StepEvent");
    let pass = answers == ["Status a", "Ack", "Status b"]
        && matches!((ack_at, step_at), (Some(x), Some(y)) if x < y);
    d.record(id, what, expected, seen.join(", "), pass);
    let _ = d.request(&HostMsg::Vent).await?;
    d.log.clear();
    Ok(())
}

/// Vent while Running: Ack, then the partial batch, then StepEvent(255, all Vented); no
/// batch or sequence edge after it.
async fn vent_while_running<T: MsgTx<HostMsg> + RawTx>(
    d: &mut Driver<'_, T>,
    caps: &Capabilities,
) -> Result<(), LinkError> {
    let id = "order.vent_running";
    let what = "Vent 70 ms after Start{Now}";
    let expected = "Ack{Vent}, then at most one (partial) SampleBatch, then StepEvent(255, all Vented); nothing of the run after it, no unprompted Status";
    let base = base_config(caps, 0);
    if let Err(e) = enter(d, Setup::Running, &base).await? {
        d.record(id, what, expected, e, false);
        return Ok(());
    }
    d.listen(Duration::from_millis(70)).await?;
    d.log.clear();
    d.send(&HostMsg::Vent).await?;
    d.listen(Duration::from_millis(300)).await?;
    let seen: Vec<String> = d
        .log
        .iter()
        .filter_map(|r| match &r.msg {
            UnitMsg::Ack {
                command: CommandKind::Vent,
            } => Some("Ack".to_string()),
            UnitMsg::SampleBatch(_) => Some("SampleBatch".into()),
            UnitMsg::StepEvent {
                step_index: 255,
                lines,
                ..
            } if *lines == LineStates::VENTED => Some("Vent StepEvent".into()),
            UnitMsg::StepEvent { .. } => Some("StepEvent".into()),
            UnitMsg::Status { .. } => Some("Status (unprompted)".into()),
            UnitMsg::Fault { .. } => None,
            m => Some(show(m)),
        })
        .collect();
    let ack = seen.iter().position(|s| s == "Ack");
    let vent = seen.iter().position(|s| s == "Vent StepEvent");
    let pass = match (ack, vent) {
        (Some(a), Some(v)) if a < v => {
            let between = &seen[a + 1..v];
            let after = &seen[v + 1..];
            between.iter().filter(|s| *s == "SampleBatch").count() <= 1
                && between.iter().all(|s| s == "SampleBatch")
                && after.is_empty()
        }
        _ => false,
    };
    d.record(id, what, expected, seen.join(", "), pass);
    d.log.clear();
    Ok(())
}
