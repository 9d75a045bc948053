//! The localhost guard: a request must name this server in its `Host` header (so that a web
//! page that rebinds its own DNS name to 127.0.0.1 cannot read the answers), and a POST that
//! carries an `Origin` must come from this server's own page (so that another site cannot
//! drive the server from the operator's browser).

use std::net::{IpAddr, SocketAddr};

use crate::{Error, Result};

/// The `Host` values the server answers to, lowercase, each with its port.
#[derive(Debug, Clone)]
pub(super) struct AllowedHosts {
    hosts: Vec<String>,
    port: u16,
}

impl AllowedHosts {
    /// The hosts for a server bound to `addr`: the bound address itself; on a loopback or
    /// unspecified address also `127.0.0.1`, `localhost` and `[::1]`; and the operator's
    /// `extra` names (`name` or `name:port`, from `--allow-host`).
    pub(super) fn new(addr: SocketAddr, extra: &[String]) -> Result<Self> {
        let port = addr.port();
        let mut names = Vec::new();
        let ip = addr.ip();
        if ip.is_loopback() || ip.is_unspecified() {
            names.extend([
                "127.0.0.1".to_owned(),
                "localhost".to_owned(),
                "[::1]".to_owned(),
            ]);
        }
        if !ip.is_unspecified() {
            names.push(match ip {
                IpAddr::V4(v4) => v4.to_string(),
                IpAddr::V6(v6) => format!("[{v6}]"),
            });
        }
        let mut hosts: Vec<String> = names.iter().map(|n| format!("{n}:{port}")).collect();
        for name in extra {
            let name = name.trim().to_ascii_lowercase();
            let valid = !name.is_empty()
                && name
                    .chars()
                    .all(|c| c.is_ascii_alphanumeric() || "-.:[]_".contains(c));
            if !valid {
                return Err(Error::invalid(
                    "--allow-host",
                    format!("{name:?} is not a host name; give a name such as robot.local or robot.local:8080"),
                ));
            }
            if has_port(&name) {
                hosts.push(name);
            } else {
                hosts.push(format!("{name}:{port}"));
            }
        }
        Ok(Self { hosts, port })
    }

    /// Whether `host` (a `Host` header) names this server. Without a port it matches only
    /// when the server is on port 80, as browsers leave the default port out.
    pub(super) fn allows(&self, host: &str) -> bool {
        let host = host.trim().to_ascii_lowercase();
        let with_port = if has_port(&host) {
            host
        } else if self.port == 80 {
            format!("{host}:80")
        } else {
            return false;
        };
        self.hosts.contains(&with_port)
    }

    /// Whether a POST with this `Origin` header (if any) to `host` is same-origin: no
    /// `Origin` (a program, not a browser page), or exactly `http://HOST`.
    pub(super) fn origin_allowed(&self, origin: Option<&str>, host: &str) -> bool {
        let Some(origin) = origin else {
            return true;
        };
        let origin = origin.trim().to_ascii_lowercase();
        let Some(authority) = origin.strip_prefix("http://") else {
            return false;
        };
        let host = host.trim().to_ascii_lowercase();
        let same = authority == host
            || (self.port == 80 && format!("{authority}:80") == host)
            || (self.port == 80 && authority == format!("{host}:80"));
        same && self.allows(authority)
    }

    /// The address to tell a refused client to use.
    pub(super) fn example(&self) -> &str {
        self.hosts
            .first()
            .map(String::as_str)
            .unwrap_or("127.0.0.1")
    }
}

/// Whether `host` ends in `:PORT` (an IPv6 literal is bracketed, so its own colons do not
/// count).
fn has_port(host: &str) -> bool {
    let after_bracket = host.rsplit(']').next().unwrap_or(host);
    let tail = if host.starts_with('[') {
        after_bracket
    } else {
        host
    };
    tail.rsplit_once(':')
        .is_some_and(|(_, p)| !p.is_empty() && p.chars().all(|c| c.is_ascii_digit()))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn loopback(port: u16) -> AllowedHosts {
        AllowedHosts::new(SocketAddr::from(([127, 0, 0, 1], port)), &[]).expect("hosts")
    }

    #[test]
    fn loopback_names_with_the_port_only() {
        let hosts = loopback(8080);
        for ok in [
            "127.0.0.1:8080",
            "localhost:8080",
            "LOCALHOST:8080",
            "[::1]:8080",
        ] {
            assert!(hosts.allows(ok), "{ok}");
        }
        for bad in [
            "evil.example:8080",
            "127.0.0.1",
            "127.0.0.1:8081",
            "localhost",
            "",
            "127.0.0.1:8080.evil.example",
            "[::1]",
        ] {
            assert!(!hosts.allows(bad), "{bad}");
        }
    }

    #[test]
    fn port_80_may_be_left_out() {
        let hosts = loopback(80);
        assert!(hosts.allows("localhost") && hosts.allows("localhost:80"));
        assert!(hosts.origin_allowed(Some("http://localhost"), "localhost:80"));
    }

    #[test]
    fn origins_must_be_this_server() {
        let hosts = loopback(8080);
        let host = "127.0.0.1:8080";
        assert!(hosts.origin_allowed(None, host));
        assert!(hosts.origin_allowed(Some("http://127.0.0.1:8080"), host));
        for bad in [
            "http://evil.example",
            "http://evil.example:8080",
            "null",
            "https://127.0.0.1:8080",
            "http://localhost:8080",
            "http://127.0.0.1:8081",
        ] {
            assert!(!hosts.origin_allowed(Some(bad), host), "{bad}");
        }
    }

    #[test]
    fn extra_hosts_on_an_unspecified_address() {
        let extra = ["robot.local".to_owned(), "10.0.0.5:9000".to_owned()];
        let hosts =
            AllowedHosts::new(SocketAddr::from(([0, 0, 0, 0], 8080)), &extra).expect("hosts");
        assert!(hosts.allows("robot.local:8080"));
        assert!(hosts.allows("10.0.0.5:9000"));
        assert!(hosts.allows("localhost:8080"));
        assert!(!hosts.allows("0.0.0.0:8080"));
        assert!(!hosts.allows("other.local:8080"));
        assert!(AllowedHosts::new(SocketAddr::from(([0, 0, 0, 0], 1)), &["a b".into()]).is_err());
    }
}
