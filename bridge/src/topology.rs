//! The shape of a set, as the bridge's security reads it: whether it runs over TLS or loopback
//! logins, which side of each pair of hosts dials, and the monitor identities. Pure functions
//! of the config, in their own module so that the session, the access control and the
//! logins ([`crate::session`], [`crate::acl`], [`crate::credentials`]) each depend on them and
//! not on each other.

use x2c_shared::config::PipelineConfig;

/// Whether the set runs over TLS (else: loopback TCP with logins).
pub fn is_tls(cfg: &PipelineConfig) -> bool {
    cfg.host_names()
        .iter()
        .any(|h| cfg.endpoint_of(h).is_some_and(|e| e.tls))
}

/// Whether `host` dials `peer`: each pair connects one way, the name that sorts first dials.
/// Loopback logins need it (`credentials`: only the dialling side is checked by password). TLS
/// sets do it too: with both sides dialling, every start and every reconnection ran two TLS
/// handshakes for one pair, one of them redundant, and Zenoh 1.10's TLS link is unsound under
/// concurrency (eclipse-zenoh/zenoh#2557). (A TLS set once did not connect within 90 s on CI
/// while both sides dialled; its logs were not kept, so that cause is not proven.)
pub fn dials(host: &str, peer: &str) -> bool {
    host < peer
}

/// Every monitor identity of the set.
pub fn monitors(cfg: &PipelineConfig) -> Vec<String> {
    let mut m: Vec<String> = cfg
        .hosts
        .values()
        .flat_map(|h| h.monitors.iter().cloned())
        .collect();
    m.sort();
    m.dedup();
    m
}
