use std::collections::HashSet;
use std::net::{IpAddr, Ipv4Addr, Ipv6Addr, SocketAddr};

use ipnet::IpNet;
use url::{Host, Url};

use crate::WebhookError;

const MAX_URL_LEN: usize = 2048;
const ALLOW_VAR: &str = "AUTORECON_WEBHOOK_ALLOW";

/// Where a webhook may go: any public unicast address, plus what the operator allows.
///
/// A host name entry allows that host whatever it resolves to, and also the addresses it
/// resolves to when a URL names them directly; an IP or CIDR entry allows matching addresses.
#[derive(Debug, Clone, Default)]
pub struct UrlPolicy {
    hosts: Vec<String>,
    nets: Vec<IpNet>,
}

impl UrlPolicy {
    /// Builds a policy from allow entries such as `localhost`, `hooks.internal`,
    /// `127.0.0.1`, `10.0.0.0/8` or `::1/128`; blank entries are ignored.
    pub fn new(allow: &[String]) -> Result<Self, WebhookError> {
        let mut policy = Self::default();
        for entry in allow.iter().map(|e| e.trim()).filter(|e| !e.is_empty()) {
            let bare = entry
                .strip_prefix('[')
                .and_then(|e| e.strip_suffix(']'))
                .unwrap_or(entry);
            if let Ok(net) = bare.parse::<IpNet>() {
                policy.nets.push(canonical_net(net));
            } else if let Ok(ip) = bare.parse::<IpAddr>() {
                policy.nets.push(canonical_net(IpNet::from(ip)));
            } else if let Some(host) = normalize_host(entry) {
                policy.hosts.push(host);
            } else {
                return Err(WebhookError::InvalidAllowEntry(entry.to_owned()));
            }
        }
        Ok(policy)
    }

    /// Parses a webhook URL: http or https, with a host, without user info, at most 2048
    /// characters. Says nothing about where the host points; see [`UrlPolicy::resolve`].
    pub fn check_syntax(&self, url: &str) -> Result<Url, WebhookError> {
        if url.len() > MAX_URL_LEN {
            return Err(WebhookError::InvalidUrl(format!(
                "longer than {MAX_URL_LEN} characters"
            )));
        }
        let parsed = Url::parse(url).map_err(|e| WebhookError::InvalidUrl(e.to_string()))?;
        if !matches!(parsed.scheme(), "http" | "https") {
            return Err(WebhookError::InvalidUrl(format!(
                "scheme {:?} is not http or https",
                parsed.scheme()
            )));
        }
        if parsed.host().is_none() {
            return Err(WebhookError::InvalidUrl("missing host".into()));
        }
        if !parsed.username().is_empty() || parsed.password().is_some() {
            return Err(WebhookError::InvalidUrl(
                "credentials in the url are not allowed".into(),
            ));
        }
        Ok(parsed)
    }

    /// Resolves the URL's host and checks every address: each must be public unicast or
    /// allowed by an entry. Returns the addresses to connect to, and only those.
    pub async fn resolve(&self, url: &Url) -> Result<Vec<SocketAddr>, WebhookError> {
        let port = url
            .port_or_known_default()
            .ok_or_else(|| WebhookError::InvalidUrl("missing port".into()))?;
        let (mut addrs, host_allowed) = match url.host() {
            Some(Host::Ipv4(ip)) => (vec![SocketAddr::new(ip.into(), port)], false),
            Some(Host::Ipv6(ip)) => (vec![SocketAddr::new(ip.into(), port)], false),
            Some(Host::Domain(domain)) => {
                let addrs: Vec<SocketAddr> = tokio::net::lookup_host((domain, port))
                    .await
                    .map_err(|e| {
                        WebhookError::Resolve(format!(
                            "cannot resolve webhook host {domain}: {}",
                            e.to_string().to_lowercase()
                        ))
                    })?
                    .collect();
                let allowed = normalize_host(domain).is_some_and(|h| self.hosts.contains(&h));
                (addrs, allowed)
            }
            None => return Err(WebhookError::InvalidUrl("missing host".into())),
        };
        let mut seen = HashSet::new();
        addrs.retain(|a| seen.insert(*a));
        if addrs.is_empty() {
            return Err(WebhookError::Resolve(format!(
                "webhook host {} has no addresses",
                url.host_str().unwrap_or_default()
            )));
        }
        if host_allowed {
            return Ok(addrs);
        }
        let mut host_entry_addrs: Option<HashSet<IpAddr>> = None;
        for addr in &addrs {
            let ip = addr.ip().to_canonical();
            let Some(kind) = classify(ip) else { continue };
            if self
                .nets
                .iter()
                .any(|n| n.contains(&ip) || n.contains(&addr.ip()))
            {
                continue;
            }
            if host_entry_addrs.is_none() {
                host_entry_addrs = Some(self.resolve_host_entries().await);
            }
            if host_entry_addrs
                .as_ref()
                .is_some_and(|set| set.contains(&ip))
            {
                continue;
            }
            return Err(WebhookError::Forbidden(format!(
                "webhook url resolves to {}, {kind}: set {ALLOW_VAR} to allow it",
                addr.ip()
            )));
        }
        Ok(addrs)
    }

    async fn resolve_host_entries(&self) -> HashSet<IpAddr> {
        let mut set = HashSet::new();
        for host in &self.hosts {
            if let Ok(found) = tokio::net::lookup_host((host.as_str(), 0)).await {
                set.extend(found.map(|a| a.ip().to_canonical()));
            }
        }
        set
    }
}

/// IPv4-mapped IPv6 entries become IPv4 ones, so that they match canonical addresses.
fn canonical_net(net: IpNet) -> IpNet {
    if let IpNet::V6(v6) = net
        && let Some(v4) = v6.addr().to_ipv4_mapped()
        && let Some(prefix) = v6.prefix_len().checked_sub(96)
        && let Ok(v4net) = ipnet::Ipv4Net::new(v4, prefix)
    {
        return IpNet::V4(v4net.trunc());
    }
    net.trunc()
}

fn normalize_host(host: &str) -> Option<String> {
    let host = host.strip_suffix('.').unwrap_or(host).to_ascii_lowercase();
    let valid = !host.is_empty()
        && host.split('.').all(|label| {
            !label.is_empty()
                && label
                    .bytes()
                    .all(|b| b.is_ascii_alphanumeric() || b == b'-' || b == b'_')
        });
    valid.then_some(host)
}

/// Whether `ip` is a public unicast address. False for loopback, private, link-local,
/// unique-local, unspecified, broadcast, multicast, carrier-grade NAT, documentation,
/// benchmarking and reserved ranges, and for IPv4-mapped, NAT64 and 6to4 forms of those.
pub fn is_public(ip: IpAddr) -> bool {
    classify(ip).is_none()
}

/// `None` for a public address, else what it is, with its article, for error messages.
fn classify(ip: IpAddr) -> Option<&'static str> {
    match ip {
        IpAddr::V4(v4) => classify_v4(v4),
        IpAddr::V6(v6) => classify_v6(v6),
    }
}

fn classify_v4(ip: Ipv4Addr) -> Option<&'static str> {
    const PRIVATE: &str = "a private address";
    const DOCUMENTATION: &str = "a documentation address";
    let kind = match ip.octets() {
        [255, 255, 255, 255] => "a broadcast address",
        [0, 0, 0, 0] => "an unspecified address",
        [0, ..] => "a this-network (0.0.0.0/8) address",
        [127, ..] => "a loopback address",
        [10, ..] | [172, 16..=31, ..] | [192, 168, ..] => PRIVATE,
        [100, 64..=127, ..] => "a carrier-grade nat (100.64.0.0/10) address",
        [169, 254, ..] => "a link-local address",
        [192, 0, 0, _] => "an ietf protocol (192.0.0.0/24) address",
        [192, 0, 2, _] | [198, 51, 100, _] | [203, 0, 113, _] => DOCUMENTATION,
        [192, 88, 99, _] => "a 6to4 relay anycast address",
        [198, 18..=19, ..] => "a benchmarking address",
        [224..=239, ..] => "a multicast address",
        [240..=255, ..] => "a reserved address",
        _ => return None,
    };
    Some(kind)
}

fn classify_v6(ip: Ipv6Addr) -> Option<&'static str> {
    if let Some(v4) = ip.to_ipv4_mapped() {
        return classify_v4(v4);
    }
    if ip.is_unspecified() {
        return Some("an unspecified address");
    }
    if ip.is_loopback() {
        return Some("a loopback address");
    }
    let s = ip.segments();
    let embedded = |hi: u16, lo: u16| Ipv4Addr::from((u32::from(hi) << 16) | u32::from(lo));
    let kind = match s[0] {
        0x0064 if s[1] == 0xff9b && s[2..6] == [0; 4] => return classify_v4(embedded(s[6], s[7])),
        0x0064 if s[1] == 0xff9b && s[2] == 1 => "a local-use nat64 address",
        0x2001 if s[1] < 0x0200 => "an ietf protocol (2001::/23) address",
        0x2001 if s[1] == 0x0db8 => "a documentation address",
        0x2002 => return classify_v4(embedded(s[1], s[2])),
        0x3fff if s[1] < 0x1000 => "a documentation address",
        0x5f00 => "an srv6 segment identifier address",
        x if x & 0xfe00 == 0xfc00 => "a unique-local address",
        x if x & 0xffc0 == 0xfe80 => "a link-local address",
        x if x & 0xffc0 == 0xfec0 => "a site-local address",
        x if x & 0xff00 == 0xff00 => "a multicast address",
        x if x & 0xe000 == 0x2000 => return None,
        _ => "a reserved address",
    };
    Some(kind)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn policy(allow: &[&str]) -> UrlPolicy {
        UrlPolicy::new(&allow.iter().map(|s| s.to_string()).collect::<Vec<_>>()).unwrap()
    }

    async fn check(policy: &UrlPolicy, url: &str) -> Result<Vec<SocketAddr>, WebhookError> {
        let url = policy.check_syntax(url)?;
        policy.resolve(&url).await
    }

    #[test]
    fn is_public_table() {
        let cases = [
            ("8.8.8.8", true),
            ("1.1.1.1", true),
            ("93.184.216.34", true),
            ("172.15.255.255", true),
            ("172.32.0.1", true),
            ("100.63.255.255", true),
            ("100.128.0.1", true),
            ("223.255.255.255", true),
            ("0.0.0.0", false),
            ("0.1.2.3", false),
            ("127.0.0.1", false),
            ("127.255.255.254", false),
            ("10.1.2.3", false),
            ("172.16.0.1", false),
            ("172.31.255.255", false),
            ("192.168.1.1", false),
            ("169.254.169.254", false),
            ("100.64.0.1", false),
            ("100.127.255.255", false),
            ("192.0.0.8", false),
            ("192.0.2.1", false),
            ("198.51.100.7", false),
            ("203.0.113.9", false),
            ("198.18.0.1", false),
            ("192.88.99.1", false),
            ("224.0.0.1", false),
            ("239.255.255.250", false),
            ("240.0.0.1", false),
            ("255.255.255.255", false),
            ("2606:4700:4700::1111", true),
            ("2001:4860:4860::8888", true),
            ("2a00:1450:4001:80b::200e", true),
            ("::", false),
            ("::1", false),
            ("fe80::1", false),
            ("febf::1", false),
            ("fec0::1", false),
            ("fc00::1", false),
            ("fd12:3456:789a::1", false),
            ("ff02::1", false),
            ("ff0e::1", false),
            ("2001:db8::1", false),
            ("2001::1", false),
            ("2001:2::1", false),
            ("3fff::1", false),
            ("100::1", false),
            ("::127.0.0.1", false),
            ("5f00::1", false),
            ("4000::1", false),
            ("::ffff:8.8.8.8", true),
            ("::ffff:127.0.0.1", false),
            ("::ffff:10.0.0.1", false),
            ("::ffff:169.254.169.254", false),
            ("::ffff:192.168.0.1", false),
            ("64:ff9b::808:808", true),
            ("64:ff9b::7f00:1", false),
            ("64:ff9b::a9fe:a9fe", false),
            ("64:ff9b:1::1", false),
            ("2002:808:808::1", true),
            ("2002:7f00:1::1", false),
            ("2002:c0a8:101::1", false),
        ];
        for (ip, public) in cases {
            let parsed: IpAddr = ip.parse().unwrap();
            assert_eq!(is_public(parsed), public, "{ip}");
        }
    }

    #[test]
    fn syntax_rejects_bad_urls() {
        let policy = UrlPolicy::default();
        for url in [
            "file:///etc/passwd",
            "ftp://example.com/x",
            "gopher://example.com/",
            "http://user:pass@example.com/",
            "https://user@example.com/",
            "http://:pass@example.com/",
            "not a url",
            "http://",
            "/relative/path",
        ] {
            assert!(
                matches!(policy.check_syntax(url), Err(WebhookError::InvalidUrl(_))),
                "{url}"
            );
        }
        let long = format!("https://example.com/{}", "a".repeat(MAX_URL_LEN));
        assert!(policy.check_syntax(&long).is_err());
        for url in [
            "https://example.com/hook?x=1",
            "http://203.0.114.1:8080/",
            "http://[2001:4860::1]/",
        ] {
            policy.check_syntax(url).unwrap();
        }
    }

    #[test]
    fn allow_entries_parse() {
        let p = policy(&[
            "localhost",
            " Hooks.Internal. ",
            "",
            "127.0.0.1",
            "10.0.0.0/8",
            "::1/128",
            "[::1]",
            "10.1.2.3/8",
            "::ffff:10.0.0.0/104",
        ]);
        assert_eq!(p.hosts, ["localhost", "hooks.internal"]);
        assert_eq!(p.nets.len(), 6);
        assert_eq!(p.nets[4], "10.0.0.0/8".parse::<IpNet>().unwrap());
        assert_eq!(p.nets[5], "10.0.0.0/8".parse::<IpNet>().unwrap());
        for bad in ["bad host", "host:8080", "http://x", "a..b", "10.0.0.0/33"] {
            assert!(
                matches!(
                    UrlPolicy::new(&[bad.to_string()]),
                    Err(WebhookError::InvalidAllowEntry(_))
                ),
                "{bad}"
            );
        }
    }

    #[tokio::test]
    async fn default_policy_rejects_non_public_targets() {
        let p = UrlPolicy::default();
        for url in [
            "http://127.0.0.1/",
            "http://127.0.0.1:8080/hook",
            "http://localhost:9000/",
            "http://LOCALHOST/",
            "http://10.1.2.3/",
            "http://169.254.169.254/latest/meta-data/",
            "http://[::1]/",
            "http://[::ffff:127.0.0.1]/",
            "http://0x7f000001/",
            "http://2130706433/",
            "http://0.0.0.0/",
            "http://[fe80::1]/",
        ] {
            let err = check(&p, url).await.unwrap_err();
            assert!(matches!(err, WebhookError::Forbidden(_)), "{url}: {err}");
        }
    }

    #[tokio::test]
    async fn forbidden_message_names_address_and_remedy() {
        let err = check(&UrlPolicy::default(), "http://127.0.0.1:1/")
            .await
            .unwrap_err();
        assert_eq!(
            err.to_string(),
            "webhook url resolves to 127.0.0.1, a loopback address: set AUTORECON_WEBHOOK_ALLOW to allow it"
        );
        let err = check(&UrlPolicy::default(), "http://169.254.169.254/")
            .await
            .unwrap_err();
        assert!(err.to_string().contains("a link-local address"), "{err}");
    }

    #[tokio::test]
    async fn public_ip_literals_are_allowed_without_lookup() {
        let addrs = check(&UrlPolicy::default(), "https://8.8.8.8/hook")
            .await
            .unwrap();
        assert_eq!(addrs, ["8.8.8.8:443".parse().unwrap()]);
        let addrs = check(&UrlPolicy::default(), "http://[2001:4860::1]:8080/")
            .await
            .unwrap();
        assert_eq!(addrs, ["[2001:4860::1]:8080".parse().unwrap()]);
    }

    #[tokio::test]
    async fn allow_entries_admit_loopback() {
        for allow in ["127.0.0.1", "127.0.0.0/8", "localhost", "::ffff:127.0.0.1"] {
            let p = policy(&[allow]);
            let addrs = check(&p, "http://127.0.0.1:8080/").await.unwrap();
            assert_eq!(addrs, ["127.0.0.1:8080".parse().unwrap()], "{allow}");
        }
        let addrs = check(&policy(&["localhost"]), "http://localhost:8080/")
            .await
            .unwrap();
        assert!(
            addrs
                .iter()
                .all(|a| a.ip().is_loopback() && a.port() == 8080)
        );
        let addrs = check(&policy(&["::1/128"]), "http://[::1]/").await.unwrap();
        assert_eq!(addrs, ["[::1]:80".parse().unwrap()]);
    }

    #[tokio::test]
    async fn allow_entries_are_narrow() {
        let p = policy(&["127.0.0.1", "hooks.internal"]);
        assert!(check(&p, "http://127.0.0.2/").await.is_err());
        assert!(check(&p, "http://10.1.2.3/").await.is_err());
        assert!(
            check(&policy(&["10.0.0.0/8"]), "http://127.0.0.1/")
                .await
                .is_err()
        );
        assert!(
            check(&policy(&["10.0.0.0/8"]), "http://10.200.0.1/")
                .await
                .is_ok()
        );
    }

    #[tokio::test]
    async fn unresolvable_host_is_a_resolve_error() {
        let err = check(&UrlPolicy::default(), "http://does-not-exist.invalid/")
            .await
            .unwrap_err();
        assert!(matches!(err, WebhookError::Resolve(_)), "{err}");
    }
}
