//! The live view's flags (`--live`, `--live-control`, `--live-rate-hz`, `--live-window-s`,
//! `--foxglove`, `--live-allow-host`, `--live-allow-origin`) for `run` and `replay`, and
//! starting its servers.

use anyhow::{bail, Context, Result};
use clap::Args;
use pumpbench_host_core::events::Subscriber;
use pumpbench_runtime::live::{
    foxglove::{FoxgloveOptions, FoxgloveServer, FoxgloveSubscriber},
    guard::Guard,
    new_token,
    server::Control,
    LiveOptions, LiveServer, NoteInbox, ViewSettings,
};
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

/// The heading of the live view's flags in `--help`.
pub const HEADING_LIVE: &str = "Live view";

/// The live view's flags.
#[derive(Debug, Clone, Args)]
pub struct LiveArgs {
    /// Serve a live page at ADDR (default 127.0.0.1:8787; port 0 picks a free one); the
    /// URL is printed at start.
    #[arg(long, value_name = "ADDR", num_args = 0..=1, default_missing_value = DEFAULT_LIVE_ADDR, help_heading = HEADING_LIVE)]
    pub live: Option<String>,
    /// With --live or --foxglove (run only): the page gets Stop, Vent and "add a note", and
    /// the Foxglove WebSocket the same as services; every request needs the token printed
    /// at start.
    #[arg(long, help_heading = HEADING_LIVE)]
    pub live_control: bool,
    /// With --live: rows per second sent to the page, Hz, [1, 100].
    #[arg(long, default_value_t = 20.0, help_heading = HEADING_LIVE)]
    pub live_rate_hz: f64,
    /// With --live: the scrolling window, s, [1, 600].
    #[arg(long, default_value_t = 30.0, help_heading = HEADING_LIVE)]
    pub live_window_s: f64,
    /// Publish the run's topics on a Foxglove WebSocket at ADDR (default 127.0.0.1:8765),
    /// for Foxglove and Lichtblick.
    #[arg(long, value_name = "ADDR", num_args = 0..=1, default_missing_value = DEFAULT_FOXGLOVE_ADDR, help_heading = HEADING_LIVE)]
    pub foxglove: Option<String>,
    /// With --live / --foxglove: also answer requests whose Host is NAME (a name for this
    /// machine; the bound address and localhost always are); repeatable; * for any
    /// (turns off the protection against DNS rebinding).
    #[arg(long, value_name = "NAME", help_heading = HEADING_LIVE)]
    pub live_allow_host: Vec<String>,
    /// With --live / --foxglove: also accept browser requests from ORIGIN
    /// (SCHEME://HOST[:PORT], e.g. https://app.foxglove.dev for Foxglove's web app; the
    /// page's own origin always is); repeatable; * for any page on any site.
    #[arg(long, value_name = "ORIGIN", help_heading = HEADING_LIVE)]
    pub live_allow_origin: Vec<String>,
}

/// The guard for a server bound to `addr`, from the flags.
fn guard_for(a: &LiveArgs, addr: SocketAddr) -> Result<Guard> {
    let g = Guard::new(addr, &a.live_allow_host, &a.live_allow_origin)?;
    if a.live_allow_host.iter().any(|h| h.trim() == "*") {
        eprintln!("warning: --live-allow-host *: any Host is answered, so a web page whose name is made to point at this machine (DNS rebinding) can read the run");
    }
    if a.live_allow_origin.iter().any(|o| o.trim() == "*") {
        eprintln!("warning: --live-allow-origin *: any web page open in a browser on this machine can watch the run{}",
            if a.live_control { " (control still needs the token)" } else { "" });
    }
    Ok(g)
}

/// `replay --live`'s flags: the page only (a replay has no unit to stop, and Foxglove opens
/// a recording directly).
#[derive(Debug, Clone, Args)]
pub struct ReplayLiveArgs {
    /// Play the recording on a live page at ADDR (default 127.0.0.1:8787; port 0 picks a
    /// free one): pause, speed, seek; the URL is printed at start.
    #[arg(long, value_name = "ADDR", num_args = 0..=1, default_missing_value = DEFAULT_LIVE_ADDR, help_heading = HEADING_LIVE)]
    pub live: Option<String>,
    /// With --live: rows per second sent to the page, Hz, [1, 100].
    #[arg(long, default_value_t = 20.0, help_heading = HEADING_LIVE)]
    pub live_rate_hz: f64,
    /// With --live: the scrolling window, s, [1, 600].
    #[arg(long, default_value_t = 30.0, help_heading = HEADING_LIVE)]
    pub live_window_s: f64,
    /// With --live: also answer requests whose Host is NAME (a name for this machine; the
    /// bound address and localhost always are); repeatable; * for any (turns off the
    /// protection against DNS rebinding).
    #[arg(long, value_name = "NAME", help_heading = HEADING_LIVE)]
    pub live_allow_host: Vec<String>,
    /// With --live: also accept browser requests from ORIGIN (SCHEME://HOST[:PORT]; the
    /// page's own origin always is); repeatable; * for any page on any site.
    #[arg(long, value_name = "ORIGIN", help_heading = HEADING_LIVE)]
    pub live_allow_origin: Vec<String>,
}

impl ReplayLiveArgs {
    /// The same settings as `run`'s flags.
    pub fn as_live_args(&self) -> LiveArgs {
        LiveArgs {
            live: self.live.clone(),
            live_control: false,
            live_rate_hz: self.live_rate_hz,
            live_window_s: self.live_window_s,
            foxglove: None,
            live_allow_host: self.live_allow_host.clone(),
            live_allow_origin: self.live_allow_origin.clone(),
        }
    }
}

/// Checks the live flags of `run` before anything is opened (`steps` and `freq_hz` are
/// the run's).
pub fn check(a: &LiveArgs, steps: usize, freq_hz: f64) -> Result<()> {
    if a.live.is_none() && a.foxglove.is_none() && a.live_control {
        bail!("--live-control goes with --live [ADDR] or --foxglove [ADDR]");
    }
    view_settings(a, steps, freq_hz)?;
    for (flag, text) in [("--live", &a.live), ("--foxglove", &a.foxglove)] {
        if let Some(t) = text {
            t.trim().parse::<SocketAddr>().with_context(|| {
                format!("{flag} {t}: expected IP:PORT, e.g. 127.0.0.1:8787 (port 0 to 65535)")
            })?;
        }
    }
    Ok(())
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
    /// Ends them (the page gets the run's last events first); at most
    /// [`pumpbench_runtime::live::server::FINISH_BOUND`] + [`pumpbench_runtime::live::foxglove::FINISH_BOUND`],
    /// whatever the viewers do; `hurry` (a signal) skips the waits for the last frames.
    pub fn finish(self, hurry: &CancellationToken) {
        if let Some(f) = self.foxglove {
            f.finish(hurry);
        }
        if let Some(l) = self.live {
            l.finish(hurry);
        }
    }
}

/// What a run hands its live servers.
pub struct RunLive<'a> {
    /// Steps per cycle.
    pub steps: usize,
    /// The step rate, Hz.
    pub freq_hz: f64,
    /// The page's title (the recording).
    pub title: &'a str,
    /// The run's settings (`run_config`): Foxglove's metadata and parameters.
    pub settings: &'a std::collections::BTreeMap<String, String>,
}

/// Starts what the flags ask for a run; returns the servers and their subscribers.
/// `cancel` is the run's: Stop and Vent from the page or from Foxglove cancel it.
pub fn start_for_run(
    a: &LiveArgs,
    run: &RunLive<'_>,
    cancel: &CancellationToken,
) -> Result<(LiveServers, Vec<Box<dyn Subscriber>>)> {
    let RunLive {
        steps,
        freq_hz,
        title,
        settings,
    } = *run;
    if a.live.is_none() && a.foxglove.is_none() && a.live_control {
        bail!("--live-control goes with --live [ADDR] or --foxglove [ADDR]");
    }
    if a.live.is_none()
        && a.foxglove.is_none()
        && !(a.live_allow_host.is_empty() && a.live_allow_origin.is_empty())
    {
        bail!(
            "--live-allow-host and --live-allow-origin go with --live [ADDR] or --foxglove [ADDR]"
        );
    }
    let mut servers = LiveServers::default();
    let mut subs: Vec<Box<dyn Subscriber>> = Vec::new();
    // One token and one note inbox for the page and Foxglove.
    let control = a.live_control.then(|| Control {
        token: new_token(),
        cancel: cancel.clone(),
        notes: NoteInbox::default(),
    });
    let mut token_shown = false;
    if let Some(text) = &a.live {
        let addr = parse_addr("--live", text)?;
        let mut view = view_settings(a, steps, freq_hz)?;
        view.title = title.to_string();
        let control = control.clone();
        let token = control.as_ref().map(|c| c.token.clone());
        let guard = guard_for(a, addr)?;
        let (server, sub) = LiveServer::start(LiveOptions {
            addr,
            view,
            control,
            guard,
        })
        .context("--live")?;
        eprintln!("live view: {}", server.url());
        if let Some(t) = token {
            eprintln!("live control token: {t}");
            eprintln!("live view with control: {}#token={t}", server.url());
            token_shown = true;
        }
        subs.push(Box::new(sub));
        servers.live = Some(server);
    }
    if let Some(text) = &a.foxglove {
        let addr = parse_addr("--foxglove", text)?;
        let (server, sub): (FoxgloveServer, FoxgloveSubscriber) =
            FoxgloveServer::start(FoxgloveOptions {
                addr,
                guard: guard_for(a, addr)?,
                settings: settings.clone(),
                control: control.clone(),
            })
            .context("--foxglove")?;
        eprintln!("foxglove websocket: ws://{}", server.addr());
        if let (Some(c), false) = (&control, token_shown) {
            eprintln!("live control token: {}", c.token);
        }
        subs.push(Box::new(sub));
        servers.foxglove = Some(server);
    }
    Ok((servers, subs))
}

/// `replay FILE --live`: serves the recording on the page until Ctrl-C.
pub fn replay_live(files: &[std::path::PathBuf], a: &ReplayLiveArgs) -> Result<u8> {
    let a = a.as_live_args();
    let Some(text) = &a.live else {
        bail!("replay: --live [ADDR] missing");
    };
    let (addr, view, guard) = crate::cli::usage::usage(
        parse_addr("--live", text)
            .and_then(|addr| Ok((addr, view_settings(&a, 6, 1.0)?, guard_for(&a, addr)?))),
    )?;
    let stop = CancellationToken::new();
    let _signal = crate::cli::run::listen_for_signals(stop.clone(), CancellationToken::new());
    let file = files
        .first()
        .map_or(std::path::Path::new(""), |p| p.as_path());
    pumpbench_runtime::live::player::serve_replay(
        files,
        LiveOptions {
            addr,
            view,
            control: None,
            guard,
        },
        1.0,
        stop,
        |s| {
            eprintln!(
                "live view: {} (replaying {}; Ctrl-C ends)",
                s.url(),
                file.display()
            );
            if let Some(t) = s.replay_token() {
                // The controls (pause, speed, seek) need it, as a run's do.
                eprintln!("live control token: {t}");
                eprintln!("live view with control: {}#token={t}", s.url());
            }
        },
    )
    .context("--live")?;
    Ok(0)
}
