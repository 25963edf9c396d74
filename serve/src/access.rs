//! Who may connect and who may drive: the `Origin` every WebSocket upgrade is checked against,
//! and the control key the server makes at start and shows only to its own user.
//!
//! A web page open in the user's browser can open a WebSocket to `127.0.0.1` (cross-site
//! WebSocket hijacking), so an upgrade whose `Origin` is not the server's own page (or one the
//! user named with `--allow-origin`) is refused before it is upgraded. A page's same origin is
//! only believed for a host that no other site can take over by DNS (an IP address, `localhost`,
//! or a name the user gave): otherwise a site whose name resolves to 127.0.0.1 (DNS rebinding)
//! would be "same origin". Clients without an `Origin` are not browsers (scripts, tests): no
//! other site can act through them.
//!
//! Connecting lets a client watch and `STOP`; driving needs the control key, which the server
//! draws from the operating system's generator at start, prints in the address it asks the
//! user to open (`/?key=…`), and never sends to anyone: no client can choose it or read it from
//! another's traffic.

use axum::http::HeaderMap;
use axum::http::header::{HOST, ORIGIN};

/// The control key's length in hex digits (128 bits).
const KEY_HEX: usize = 32;

/// The secret that lets a link client drive.
#[derive(Clone, PartialEq, Eq)]
pub struct ControlKey(String);

impl std::fmt::Debug for ControlKey {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        // Never in a log by accident.
        f.write_str("ControlKey(…)")
    }
}

impl ControlKey {
    /// A fresh key from the operating system's generator.
    pub fn random() -> Self {
        use rand::RngExt;
        let mut rng = rand::rng();
        Self(
            (0..KEY_HEX)
                .map(|_| char::from_digit(rng.random_range(0..16), 16).unwrap_or('0'))
                .collect(),
        )
    }

    /// A given key (tests, and a user who wants a fixed one): at least 16 characters of
    /// `[0-9A-Za-z_-]`, so it fits an address unescaped and cannot be guessed by trying.
    pub fn new(key: &str) -> anyhow::Result<Self> {
        if key.len() < 16
            || key.len() > 128
            || !key
                .bytes()
                .all(|b| b.is_ascii_alphanumeric() || b == b'-' || b == b'_')
        {
            anyhow::bail!("a control key is 16 to 128 characters of letters, digits, `-` and `_`");
        }
        Ok(Self(key.into()))
    }

    /// The key's text, for the address printed at start.
    pub fn expose(&self) -> &str {
        &self.0
    }

    /// Whether `given` is the key, in time that does not depend on where they differ.
    pub fn matches(&self, given: &str) -> bool {
        let (a, b) = (self.0.as_bytes(), given.as_bytes());
        a.len() == b.len() && a.iter().zip(b).fold(0u8, |d, (x, y)| d | (x ^ y)) == 0
    }
}

/// Which pages may open the server's WebSockets.
#[derive(Debug, Clone, Default)]
pub struct OriginPolicy {
    /// Origins allowed besides the server's own page (`--allow-origin`), as
    /// `scheme://host[:port]`, lower case, without a trailing slash.
    allowed: Vec<String>,
}

impl OriginPolicy {
    /// The server's own pages, and `allowed` (each `scheme://host[:port]`).
    pub fn new(allowed: &[String]) -> anyhow::Result<Self> {
        let allowed = allowed
            .iter()
            .map(|o| {
                let o = o.trim_end_matches('/').to_ascii_lowercase();
                let rest = o
                    .strip_prefix("http://")
                    .or_else(|| o.strip_prefix("https://"));
                match rest {
                    Some(host) if !host.is_empty() && !host.contains(['/', '?', '#', '@']) => {
                        Ok(o)
                    }
                    _ => anyhow::bail!(
                        "--allow-origin {o}: expected an origin, scheme://host[:port] (e.g. https://robot.example)"
                    ),
                }
            })
            .collect::<anyhow::Result<_>>()?;
        Ok(Self { allowed })
    }

    /// Whether an upgrade with `headers` may proceed; the refusal says why.
    pub fn check(&self, headers: &HeaderMap) -> Result<(), &'static str> {
        let Some(origin) = headers.get(ORIGIN) else {
            return Ok(());
        };
        let origin = origin
            .to_str()
            .map_err(|_| "the Origin header is not text")?
            .trim_end_matches('/')
            .to_ascii_lowercase();
        if self.allowed.contains(&origin) {
            return Ok(());
        }
        let host = headers
            .get(HOST)
            .and_then(|h| h.to_str().ok())
            .map(str::to_ascii_lowercase)
            .ok_or("a request with an Origin needs a Host header")?;
        let own = origin
            .strip_prefix("http://")
            .or_else(|| origin.strip_prefix("https://"))
            .is_some_and(|h| h == host);
        if !own {
            return Err(
                "this page's origin may not connect (start the server with --allow-origin to allow it)",
            );
        }
        if !rebind_proof(&host) {
            return Err(
                "the page was loaded by a host name, which another site could point here: open the server by its address or localhost, or name it with --allow-origin",
            );
        }
        Ok(())
    }
}

/// Whether `host` (a Host header: name or address, with an optional port) is one that no
/// other site can make resolve here: an IP address or `localhost`.
fn rebind_proof(host: &str) -> bool {
    let name = match host.strip_prefix('[') {
        // `[v6]:port`
        Some(rest) => {
            return rest
                .split(']')
                .next()
                .is_some_and(|a| a.parse::<std::net::Ipv6Addr>().is_ok());
        }
        None => host.rsplit_once(':').map_or(host, |(n, _)| n),
    };
    name == "localhost" || name.parse::<std::net::Ipv4Addr>().is_ok()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn headers(origin: Option<&str>, host: &str) -> HeaderMap {
        let mut h = HeaderMap::new();
        h.insert(HOST, host.parse().unwrap());
        if let Some(o) = origin {
            h.insert(ORIGIN, o.parse().unwrap());
        }
        h
    }

    #[test]
    fn only_the_servers_own_page_or_a_named_origin_may_upgrade() {
        let p = OriginPolicy::new(&["https://Robot.example/".into()]).unwrap();
        assert!(p.check(&headers(None, "127.0.0.1:8080")).is_ok());
        assert!(
            p.check(&headers(Some("http://127.0.0.1:8080"), "127.0.0.1:8080"))
                .is_ok()
        );
        assert!(
            p.check(&headers(Some("http://localhost:8080"), "localhost:8080"))
                .is_ok()
        );
        assert!(
            p.check(&headers(Some("http://[::1]:80"), "[::1]:80"))
                .is_ok()
        );
        assert!(
            p.check(&headers(Some("https://robot.example"), "127.0.0.1:8080"))
                .is_ok()
        );
        // Another site; another port of the same host; a rebound name.
        assert!(
            p.check(&headers(Some("http://evil.example"), "127.0.0.1:8080"))
                .is_err()
        );
        assert!(
            p.check(&headers(Some("http://127.0.0.1:9999"), "127.0.0.1:8080"))
                .is_err()
        );
        assert!(
            p.check(&headers(
                Some("http://evil.example:8080"),
                "evil.example:8080"
            ))
            .is_err()
        );
        assert!(OriginPolicy::new(&["robot.example".into()]).is_err());
        assert!(OriginPolicy::new(&["https://a.example/path".into()]).is_err());
    }

    #[test]
    fn the_key_is_random_matched_exactly_and_never_printed_by_debug() {
        let (a, b) = (ControlKey::random(), ControlKey::random());
        assert_ne!(a, b);
        assert_eq!(a.expose().len(), KEY_HEX);
        assert!(a.matches(a.expose()));
        assert!(!a.matches(b.expose()));
        assert!(!a.matches(&a.expose()[1..]));
        assert!(!format!("{a:?}").contains(a.expose()));
        assert!(ControlKey::new("short").is_err());
        assert!(ControlKey::new("0123456789abcdef/").is_err());
        assert!(ControlKey::new("0123456789abcdef").is_ok());
    }
}
