//! The live view's flags (`--live`, `--live-control`, `--live-rate-hz`, `--live-window-s`,
//! `--foxglove`) for `run` and `replay`, and starting its servers.

use anyhow::{bail, Context, Result};
use clap::Args;
use pumpbench_host_core::events::Subscriber;
use pumpbench_runtime::live::foxglove::FoxgloveServer;
use pumpbench_runtime::live::foxglove::FoxgloveSubscriber;
use pumpbench_runtime::live::new_token;
use pumpbench_runtime::live::server::Control;
use pumpbench_runtime::live::LiveOptions;
use pumpbench_runtime::live::LiveServer;
use pumpbench_runtime::live::NoteInbox;
use pumpbench_runtime::live::ViewSettings;
use std::net::SocketAddr;
use tokio_util::sync::CancellationToken;

/// The page's default address.
pub const DEFAULT_LIVE_ADDR: &str = "127.0.0.1:8787";
/// The Foxglove WebSocket's default address.
pub const DEFAULT_FOXGLOVE_ADDR: &str = "127.0.0.1:8765";
/// `--live-rate-hz`'s range, Hz.
pub const RATE_RANGE_HZ: (f64, f64) = (1.0, 100.0);
/// `--live-window-s`'s range, s.
pub const WINDOW_RANGE_S: (f64, f64) = (1.0, 600.0);

/// The live view's flags.
#[derive(Debug, Clone, Args)]
pub struct LiveArgs {
    /// Serve a live page at ADDR (default 127.0.0.1:8787; port 0 picks a free one); the
    /// URL is printed at start.
    #[arg(long, value_name = "ADDR", num_args = 0..=1, default_missing_value = DEFAULT_LIVE_ADDR)]
    pub live: Option<String>,
    /// With --live (run only): the page gets Stop, Vent and "add a note"; every request
    /// needs the token printed at start.
    #[arg(long)]
    pub live_control: bool,
    /// With --live: rows per second sent to the page, Hz, [1, 100].
    #[arg(long, default_value_t = 20.0)]
    pub live_rate_hz: f64,
    /// With --live: the scrolling window, s, [1, 600].
    #[arg(long, default_value_t = 30.0)]
    pub live_window_s: f64,
    /// Publish the run's topics on a Foxglove WebSocket at ADDR (default 127.0.0.1:8765),
    /// for Foxglove and Lichtblick.
    #[arg(long, value_name = "ADDR", num_args = 0..=1, default_missing_value = DEFAULT_FOXGLOVE_ADDR)]
    pub foxglove: Option<String>,
}

/// Parses an address flag.
fn parse_addr(flag: &str, text: &str) -> Result<SocketAddr> {
    let addr: SocketAddr = text.trim().parse().with_context(|| {
        format!("{flag} {text}: expected IP:PORT, e.g. 127.0.0.1:8787 (port 0 to 65535)")
    })?;
    if !addr.ip().is_loopback() {
        eprintln!(
            "warning: {flag} {addr} is not a loopback address: anyone who can reach it sees the run{}",
            if flag == "--live" { " (and, with --live-control and the token, can stop it)" } else { "" }
        );
    }
    Ok(addr)
}

/// The view's settings from the flags (steps and f are the caller's).
pub fn view_settings(a: &LiveArgs, steps: usize, freq_hz: f64) -> Result<ViewSettings> {
    if !(a.live_rate_hz >= RATE_RANGE_HZ.0 && a.live_rate_hz <= RATE_RANGE_HZ.1) {
        bail!(
            "--live-rate-hz = {} is out of range; allowed [{}, {}]",
            a.live_rate_hz,
            RATE_RANGE_HZ.0,
            RATE_RANGE_HZ.1
        );
    }
    if !(a.live_window_s >= WINDOW_RANGE_S.0 && a.live_window_s <= WINDOW_RANGE_S.1) {
        bail!(
            "--live-window-s = {} is out of range; allowed [{}, {}]",
            a.live_window_s,
            WINDOW_RANGE_S.0,
            WINDOW_RANGE_S.1
        );
    }
    Ok(ViewSettings {
        rate_hz: a.live_rate_hz,
        window_s: a.live_window_s,
        steps,
        freq_hz,
        mode: "run",
        control: a.live_control,
        title: String::new(),
    })
}

/// The servers a run started, to be finished after it.
#[derive(Default)]
pub struct LiveServers {
    live: Option<LiveServer>,
    foxglove: Option<FoxgloveServer>,
}

impl LiveServers {
    /// Ends them (the page gets the run's last events first).
    pub fn finish(self) {
        if let Some(f) = self.foxglove {
            f.finish();
        }
        if let Some(l) = self.live {
            l.finish();
        }
    }
}

/// Starts what the flags ask for a run; returns the servers and their subscribers.
/// `cancel` is the run's: Stop and Vent from the page cancel it.
pub fn start_for_run(
    a: &LiveArgs,
    steps: usize,
    freq_hz: f64,
    title: &str,
    cancel: &CancellationToken,
) -> Result<(LiveServers, Vec<Box<dyn Subscriber>>)> {
    if a.live.is_none() && a.live_control {
        bail!("--live-control goes with --live [ADDR]");
    }
    let mut servers = LiveServers::default();
    let mut subs: Vec<Box<dyn Subscriber>> = Vec::new();
    if let Some(text) = &a.live {
        let addr = parse_addr("--live", text)?;
        let mut view = view_settings(a, steps, freq_hz)?;
        view.title = title.to_string();
        let control = a.live_control.then(|| Control {
            token: new_token(),
            cancel: cancel.clone(),
            notes: NoteInbox::default(),
        });
        let token = control.as_ref().map(|c| c.token.clone());
        let (server, sub) = LiveServer::start(LiveOptions {
            addr,
            view,
            control,
        })
        .context("--live")?;
        eprintln!("live view: {}", server.url());
        if let Some(t) = token {
            eprintln!("live control token: {t}");
            eprintln!("live view with control: {}#token={t}", server.url());
        }
        subs.push(Box::new(sub));
        servers.live = Some(server);
    }
    if let Some(text) = &a.foxglove {
        let addr = parse_addr("--foxglove", text)?;
        let (server, sub): (FoxgloveServer, FoxgloveSubscriber) =
            FoxgloveServer::start(addr).context("--foxglove")?;
        eprintln!("foxglove websocket: ws://{}", server.addr());
        subs.push(Box::new(sub));
        servers.foxglove = Some(server);
    }
    Ok((servers, subs))
}

/// `replay FILE --live`: serves the recording on the page until Ctrl-C.
pub fn replay_live(file: &std::path::Path, a: &LiveArgs) -> Result<u8> {
    if a.live_control {
        bail!("--live-control is for `run`: a replay has no unit to stop");
    }
    if a.foxglove.is_some() {
        bail!("--foxglove is for `run`; open a recording in Foxglove or Lichtblick directly (File → Open)");
    }
    let Some(text) = &a.live else {
        bail!("replay: --live [ADDR] missing");
    };
    let addr = parse_addr("--live", text)?;
    let view = view_settings(a, 6, 1.0)?;
    let stop = CancellationToken::new();
    let _signal = crate::cli::run::listen_for_signals(stop.clone());
    pumpbench_runtime::live::player::serve_replay(
        file,
        LiveOptions {
            addr,
            view,
            control: None,
        },
        1.0,
        stop,
        |s| {
            eprintln!(
                "live view: {} (replaying {}; Ctrl-C ends)",
                s.url(),
                file.display()
            )
        },
    )
    .context("--live")?;
    Ok(0)
}
