//! Subscribers of the event stream that need the async runtime.
use pumpbench_host_core::{
    events::{RunEvent, Subscriber},
    Nanos,
};
use std::sync::{
    atomic::{AtomicU64, Ordering},
    Arc,
};

/// A subscriber that forwards every event into a bounded tokio channel (for an async
/// task); a full queue drops the event and counts it, never blocks.
pub struct ChannelSubscriber {
    tx: tokio::sync::mpsc::Sender<(Nanos, RunEvent)>,
    dropped: Arc<AtomicU64>,
    /// Forward only events that pass this filter.
    filter: fn(&RunEvent) -> bool,
}

impl ChannelSubscriber {
    /// A subscriber with a queue of `capacity` events, and the receiver with its drop
    /// counter.
    pub fn new(
        capacity: usize,
        filter: fn(&RunEvent) -> bool,
    ) -> (
        Self,
        tokio::sync::mpsc::Receiver<(Nanos, RunEvent)>,
        Arc<AtomicU64>,
    ) {
        let (tx, rx) = tokio::sync::mpsc::channel(capacity.max(1));
        let dropped = Arc::new(AtomicU64::new(0));
        (
            ChannelSubscriber {
                tx,
                dropped: dropped.clone(),
                filter,
            },
            rx,
            dropped,
        )
    }
}

impl Subscriber for ChannelSubscriber {
    fn on_event(&mut self, log_time: Nanos, ev: &RunEvent) {
        if (self.filter)(ev) && self.tx.try_send((log_time, ev.clone())).is_err() {
            self.dropped.fetch_add(1, Ordering::Relaxed);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use pumpbench_host_core::events::{not_raw, EventBus, EventSink, LogLevel};

    fn log_at(bus: &mut EventBus, host_s: f64, text: &str) {
        bus.set_host_now(host_s);
        bus.log(LogLevel::Info, "test", text);
    }

    #[test]
    fn a_full_channel_counts_drops_and_does_not_block() {
        let (sub, mut rx, dropped) = ChannelSubscriber::new(2, not_raw);
        let mut bus = EventBus::new(0, Some(0));
        bus.subscribe(Box::new(sub));
        bus.origin(0);
        for i in 0..5 {
            log_at(&mut bus, f64::from(i), "x");
        }
        assert_eq!(dropped.load(Ordering::Relaxed), 3);
        assert!(rx.try_recv().is_ok() && rx.try_recv().is_ok() && rx.try_recv().is_err());
    }
}
