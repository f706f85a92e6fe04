//! Who may use the live servers: the lab's own browser, not any page it visits.
//!
//! Two rules, checked on every request before any handler runs (both servers, the page's
//! and the Foxglove WebSocket):
//!
//! - **Host** (against DNS rebinding: a page on `evil.example` whose name is made to
//!   resolve to 127.0.0.1 reaches the server with `Host: evil.example`): the request's
//!   `Host` must name the bound address (an IP literal; any IP literal when bound to
//!   0.0.0.0 or `::`, since an address typed as a number cannot be rebound), `localhost`,
//!   or a name the user added (`--live-allow-host NAME`). The port is not compared: the
//!   connection reached this port already.
//! - **Origin** (a WebSocket is not bound by the browser's same-origin rule, and a form
//!   or `text/plain` POST is sent cross-origin without asking): a request that carries an
//!   `Origin` must come from the page's own origin (`http://` or `https://` and the
//!   request's own `Host`) or from one the user added (`--live-allow-origin ORIGIN`, e.g.
//!   `https://app.foxglove.dev`). Browsers send `Origin` on every WebSocket upgrade and
//!   every POST; a request without one is not from a browser page (a script, Foxglove's
//!   desktop app, the tests) and passes this rule (control still needs the token).
//!
//! `*` as a name or origin turns that rule off, on purpose (docs/LIVE.md says when).
//! Everything here is sans-IO: header bytes in, a verdict out.

use std::net::{IpAddr, SocketAddr};

/// Longest `Host` or `Origin` value considered (longer ones are refused).
pub const MAX_HEADER_CHARS: usize = 512;

/// A name or origin the user gave that cannot be used.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[non_exhaustive]
pub enum AllowError {
    /// `--live-allow-host` is not a host name or IP address.
    #[error("--live-allow-host {given:?}: expected a host name (letters, digits, '-', '.'; up to 253 characters), an IP address, or * for any")]
    Host {
        /// What was given.
        given: String,
    },
    /// `--live-allow-origin` is not `scheme://host[:port]`.
    #[error("--live-allow-origin {given:?}: expected SCHEME://HOST[:PORT] (e.g. https://app.foxglove.dev), null, or * for any")]
    Origin {
        /// What was given.
        given: String,
    },
}

/// Why a request was refused.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[non_exhaustive]
pub enum Refusal {
    /// No `Host` header, or one that does not parse.
    #[error("a request needs a valid Host header")]
    BadHost,
    /// A `Host` that is not on the list.
    #[error("Host {0} is not allowed (the bound address and localhost are; add a name with --live-allow-host NAME)")]
    HostNotAllowed(String),
    /// An `Origin` that is not the page's own nor on the list.
    #[error("Origin {0} is not allowed (the page's own origin is; add one with --live-allow-origin ORIGIN)")]
    OriginNotAllowed(String),
}

/// The allow-lists of one server.
#[derive(Debug, Clone)]
pub struct Guard {
    bound: IpAddr,
    hosts: Vec<String>,
    any_host: bool,
    origins: Vec<String>,
    any_origin: bool,
}

/// Lower-cases and drops one trailing dot (`LocalHost.` is `localhost`).
fn norm_name(s: &str) -> String {
    let s = s.strip_suffix('.').unwrap_or(s);
    s.to_ascii_lowercase()
}

/// A DNS name as RFC 1123 allows it (no IP literal).
fn is_dns_name(s: &str) -> bool {
    !s.is_empty()
        && s.len() <= 253
        && s.split('.').all(|label| {
            !label.is_empty()
                && label.len() <= 63
                && !label.starts_with('-')
                && !label.ends_with('-')
                && label
                    .bytes()
                    .all(|b| b.is_ascii_alphanumeric() || b == b'-' || b == b'_')
        })
}

/// The host part of a `Host` value (`name`, `name:port`, `1.2.3.4:port`, `[::1]:port`):
/// an IP address or a lower-cased DNS name. `None` when it does not parse.
pub fn parse_host(value: &str) -> Option<HostName> {
    if value.is_empty() || value.len() > MAX_HEADER_CHARS {
        return None;
    }
    let (host, port) = if let Some(rest) = value.strip_prefix('[') {
        let (inner, after) = rest.split_once(']')?;
        let ip: std::net::Ipv6Addr = inner.parse().ok()?;
        let port = match after {
            "" => None,
            p => Some(p.strip_prefix(':')?),
        };
        return check_port(port).then_some(HostName::Ip(IpAddr::V6(ip)));
    } else {
        match value.rsplit_once(':') {
            Some((h, p)) => (h, Some(p)),
            None => (value, None),
        }
    };
    if !check_port(port) {
        return None;
    }
    if let Ok(ip) = host.parse::<std::net::Ipv4Addr>() {
        return Some(HostName::Ip(IpAddr::V4(ip)));
    }
    let name = norm_name(host);
    // A name of digits and dots that is not an IPv4 address (`127.1`, `0x7f.1`) is
    // refused: resolvers read some of them as addresses.
    if name.bytes().all(|b| b.is_ascii_digit() || b == b'.') || name.starts_with("0x") {
        return None;
    }
    is_dns_name(&name).then_some(HostName::Name(name))
}

fn check_port(port: Option<&str>) -> bool {
    match port {
        None => true,
        Some(p) => !p.is_empty() && p.len() <= 5 && p.parse::<u16>().is_ok(),
    }
}

/// A parsed host.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum HostName {
    /// An IP literal.
    Ip(IpAddr),
    /// A DNS name, lower-cased, without a trailing dot.
    Name(String),
}

/// An origin as the browser serialises it, normalised: `scheme://host[:port]` lower-cased,
/// the default port (80 for http, 443 for https) dropped; `null` stays `null`.
pub fn norm_origin(value: &str) -> Option<String> {
    if value.is_empty() || value.len() > MAX_HEADER_CHARS || !value.is_ascii() {
        return None;
    }
    let v = value.to_ascii_lowercase();
    if v == "null" {
        return Some(v);
    }
    let (scheme, rest) = v.split_once("://")?;
    if scheme.is_empty()
        || !scheme
            .bytes()
            .all(|b| b.is_ascii_alphanumeric() || b == b'+' || b == b'-' || b == b'.')
    {
        return None;
    }
    let rest = rest.strip_suffix('/').unwrap_or(rest);
    if rest.contains(['/', '?', '#', '@']) {
        return None;
    }
    let (host_text, port) = if let Some(r) = rest.strip_prefix('[') {
        let (inner, after) = r.split_once(']')?;
        let port = match after {
            "" => None,
            a => Some(a.strip_prefix(':')?),
        };
        (format!("[{inner}]"), port)
    } else {
        match rest.split_once(':') {
            Some((h, p)) => (h.to_string(), Some(p)),
            None => (rest.to_string(), None),
        }
    };
    if !check_port(port) {
        return None;
    }
    let port: Option<u16> = port.and_then(|p| p.parse().ok());
    let host = parse_host(&host_text)?;
    let port = match (scheme, port) {
        ("http" | "ws", Some(80)) | ("https" | "wss", Some(443)) => None,
        (_, p) => p,
    };
    let host = match host {
        HostName::Ip(IpAddr::V6(ip)) => format!("[{ip}]"),
        HostName::Ip(ip) => ip.to_string(),
        HostName::Name(n) => n,
    };
    Some(match port {
        Some(p) => format!("{scheme}://{host}:{p}"),
        None => format!("{scheme}://{host}"),
    })
}

impl Guard {
    /// The rules for a server bound to `bound`, with the names and origins the user added.
    pub fn new(
        bound: SocketAddr,
        hosts: &[String],
        origins: &[String],
    ) -> Result<Guard, AllowError> {
        let mut g = Guard {
            bound: bound.ip(),
            hosts: vec!["localhost".into()],
            any_host: false,
            origins: Vec::new(),
            any_origin: false,
        };
        for h in hosts {
            let t = h.trim();
            if t == "*" {
                g.any_host = true;
                continue;
            }
            match parse_host(t) {
                Some(HostName::Name(n)) if !t.contains(':') => g.hosts.push(n),
                Some(HostName::Ip(ip)) => g.hosts.push(ip.to_string()),
                _ => return Err(AllowError::Host { given: h.clone() }),
            }
        }
        for o in origins {
            let t = o.trim();
            if t == "*" {
                g.any_origin = true;
                continue;
            }
            match norm_origin(t) {
                Some(n) => g.origins.push(n),
                None => return Err(AllowError::Origin { given: o.clone() }),
            }
        }
        Ok(g)
    }

    /// Whether the `Host` value (`None`: no header) may reach the server.
    pub fn check_host(&self, host: Option<&[u8]>) -> Result<(), Refusal> {
        let text = host
            .and_then(|h| std::str::from_utf8(h).ok())
            .ok_or(Refusal::BadHost)?;
        let parsed = parse_host(text);
        if self.any_host {
            return parsed.map(|_| ()).ok_or(Refusal::BadHost);
        }
        let ok = match parsed.ok_or(Refusal::BadHost)? {
            HostName::Ip(ip) => {
                ip == self.bound
                    || self.bound.is_unspecified()
                    || self.hosts.contains(&ip.to_string())
            }
            HostName::Name(n) => self.hosts.contains(&n),
        };
        if ok {
            Ok(())
        } else {
            Err(Refusal::HostNotAllowed(crate::live::escape_text(text, 80)))
        }
    }

    /// Whether a request with this `Origin` (`None`: no header) and this `Host` may go on.
    /// Call after [`Guard::check_host`].
    pub fn check_origin(&self, origin: Option<&[u8]>, host: Option<&[u8]>) -> Result<(), Refusal> {
        let Some(origin) = origin else {
            return Ok(());
        };
        if self.any_origin {
            return Ok(());
        }
        let shown = || crate::live::escape_text(&String::from_utf8_lossy(origin), 80);
        let o = std::str::from_utf8(origin)
            .ok()
            .and_then(norm_origin)
            .ok_or_else(|| Refusal::OriginNotAllowed(shown()))?;
        if self.origins.contains(&o) {
            return Ok(());
        }
        let own = host
            .and_then(|h| std::str::from_utf8(h).ok())
            .filter(|h| parse_host(h).is_some());
        let same = own.is_some_and(|h| {
            ["http", "https"]
                .iter()
                .any(|s| norm_origin(&format!("{s}://{h}")).is_some_and(|mine| mine == o))
        });
        if same {
            Ok(())
        } else {
            Err(Refusal::OriginNotAllowed(shown()))
        }
    }

    /// Both rules.
    pub fn check(&self, host: Option<&[u8]>, origin: Option<&[u8]>) -> Result<(), Refusal> {
        self.check_host(host)?;
        self.check_origin(origin, host)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn guard(bound: &str) -> Guard {
        Guard::new(bound.parse().unwrap(), &[], &[]).unwrap()
    }

    #[test]
    fn the_bound_address_and_localhost_pass_other_names_do_not() {
        let g = guard("127.0.0.1:8787");
        for ok in [
            "127.0.0.1:8787",
            "127.0.0.1",
            "localhost:8787",
            "LOCALHOST",
            "localhost.",
        ] {
            assert_eq!(g.check_host(Some(ok.as_bytes())), Ok(()), "{ok}");
        }
        for bad in [
            "evil.example",
            "evil.example:8787",
            "127.0.0.2:8787",
            "localhost.evil.example",
            "[::1]:8787",
        ] {
            assert!(
                matches!(
                    g.check_host(Some(bad.as_bytes())),
                    Err(Refusal::HostNotAllowed(_))
                ),
                "{bad}"
            );
        }
        for junk in [
            "",
            "127.0.0.1:99999",
            "a b",
            "127.1",
            "0x7f.1",
            "[::1",
            "x:",
            "é.example",
        ] {
            assert_eq!(
                g.check_host(Some(junk.as_bytes())),
                Err(Refusal::BadHost),
                "{junk:?}"
            );
        }
        assert_eq!(g.check_host(None), Err(Refusal::BadHost));
        assert_eq!(g.check_host(Some(b"\xff\xfe")), Err(Refusal::BadHost));
    }

    #[test]
    fn bound_to_every_interface_any_ip_literal_passes_but_no_unlisted_name() {
        let g = guard("0.0.0.0:8787");
        assert_eq!(g.check_host(Some(b"192.168.1.20:8787")), Ok(()));
        assert_eq!(g.check_host(Some(b"[fe80::1]:8787")), Ok(()));
        assert!(g.check_host(Some(b"lab-pc:8787")).is_err());
        let g = Guard::new("0.0.0.0:8787".parse().unwrap(), &["Lab-PC".into()], &[]).unwrap();
        assert_eq!(g.check_host(Some(b"lab-pc:8787")), Ok(()));
        let v6 = guard("[::1]:8787");
        assert_eq!(v6.check_host(Some(b"[::1]:8787")), Ok(()));
        assert!(v6.check_host(Some(b"127.0.0.1:8787")).is_err());
    }

    #[test]
    fn origins_must_be_the_pages_own_or_listed() {
        let g = Guard::new(
            "127.0.0.1:8787".parse().unwrap(),
            &[],
            &["https://app.foxglove.dev/".into()],
        )
        .unwrap();
        let h = Some(&b"127.0.0.1:8787"[..]);
        assert_eq!(
            g.check_origin(None, h),
            Ok(()),
            "no Origin: not a browser page"
        );
        assert_eq!(g.check_origin(Some(b"http://127.0.0.1:8787"), h), Ok(()));
        assert_eq!(g.check_origin(Some(b"HTTP://127.0.0.1:8787"), h), Ok(()));
        assert_eq!(g.check_origin(Some(b"https://app.foxglove.dev"), h), Ok(()));
        for bad in [
            "http://evil.example",
            "http://127.0.0.1:8788",
            "http://127.0.0.1",
            "http://localhost:8787",
            "null",
            "https://app.foxglove.dev.evil.example",
            "http://127.0.0.1:8787.evil.example",
            "http://127.0.0.1:8787@evil.example",
            "",
        ] {
            assert!(
                matches!(
                    g.check_origin(Some(bad.as_bytes()), h),
                    Err(Refusal::OriginNotAllowed(_))
                ),
                "{bad:?}"
            );
        }
        // The page opened as localhost has the origin http://localhost:8787.
        let lh = Some(&b"localhost:8787"[..]);
        assert_eq!(g.check_origin(Some(b"http://localhost:8787"), lh), Ok(()));
    }

    #[test]
    fn star_opens_a_rule_on_purpose_and_bad_flags_are_named() {
        let g = Guard::new("127.0.0.1:1".parse().unwrap(), &["*".into()], &["*".into()]).unwrap();
        assert_eq!(
            g.check(Some(b"evil.example"), Some(b"http://evil.example")),
            Ok(())
        );
        assert_eq!(
            g.check(None, None),
            Err(Refusal::BadHost),
            "a Host is still needed"
        );
        let e = Guard::new("127.0.0.1:1".parse().unwrap(), &["a b".into()], &[]).unwrap_err();
        assert!(e.to_string().contains("--live-allow-host"), "{e}");
        let e = Guard::new("127.0.0.1:1".parse().unwrap(), &["lab:80".into()], &[]).unwrap_err();
        assert!(e.to_string().contains("--live-allow-host"), "{e}");
        let e = Guard::new(
            "127.0.0.1:1".parse().unwrap(),
            &[],
            &["app.foxglove.dev".into()],
        )
        .unwrap_err();
        assert!(e.to_string().contains("--live-allow-origin"), "{e}");
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(crate::live::fuzz_cases()))]

        /// Arbitrary header bytes never panic, and nothing passes that is not on the lists.
        #[test]
        fn arbitrary_headers_never_panic_and_never_pass_unlisted(
            host in proptest::collection::vec(any::<u8>(), 0..80),
            origin in proptest::option::of(proptest::collection::vec(any::<u8>(), 0..80)),
        ) {
            let g = guard("127.0.0.1:8787");
            let r = g.check(Some(&host), origin.as_deref());
            if r.is_ok() {
                let h = std::str::from_utf8(&host).unwrap();
                let name = match parse_host(h).unwrap() {
                    HostName::Ip(ip) => ip.to_string(),
                    HostName::Name(n) => n,
                };
                prop_assert!(name == "127.0.0.1" || name == "localhost", "{h:?}");
                if let Some(o) = &origin {
                    let o = norm_origin(std::str::from_utf8(o).unwrap()).unwrap();
                    prop_assert!(o.starts_with("http://") || o.starts_with("https://"), "{o}");
                    prop_assert!(o.ends_with(&format!("://{name}")) || o.contains(&format!("://{name}:")), "{o}");
                }
            }
        }

        /// Any name made of DNS labels other than the listed ones is refused, with any port.
        #[test]
        fn other_dns_names_are_refused(
            labels in proptest::collection::vec("[a-z][a-z0-9-]{0,8}[a-z0-9]", 1..4),
            port in proptest::option::of(any::<u16>()),
        ) {
            let name = labels.join(".");
            prop_assume!(name != "localhost");
            let g = guard("127.0.0.1:8787");
            let host = match port { Some(p) => format!("{name}:{p}"), None => name.clone() };
            prop_assert!(g.check_host(Some(host.as_bytes())).is_err());
            // Its origin too, from a page on the allowed host.
            let o = format!("http://{host}");
            prop_assert!(g.check_origin(Some(o.as_bytes()), Some(b"127.0.0.1:8787")).is_err());
        }

        /// The page's own origin passes for every port it may be served on.
        #[test]
        fn the_pages_own_origin_passes_on_any_port(port in 1u16..) {
            let bound = SocketAddr::from(([127, 0, 0, 1], port));
            let g = Guard::new(bound, &[], &[]).unwrap();
            for host in [format!("127.0.0.1:{port}"), format!("localhost:{port}")] {
                let o = format!("http://{host}");
                prop_assert_eq!(g.check(Some(host.as_bytes()), Some(o.as_bytes())), Ok(()));
            }
        }
    }
}
