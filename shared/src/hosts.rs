//! The machines of a multi-host set (`[hosts]` in the pipeline config).
//!
//! Inside a host nothing changes: iceoryx2 is the transport. Between hosts one bridge process
//! per host (`x2c-bridge`) carries what crosses over Eclipse Zenoh. This module holds the
//! config side: each host's Zenoh endpoint, which stage runs where, and the rules an endpoint
//! must follow before anything is started:
//!
//! - `tcp/<ip>:<port>` only on loopback (tests, demos on one machine): plain TCP would let
//!   anyone on a lab network publish control vectors to the robot or read a person's face;
//! - `tls/<host>:<port>` anywhere, with the host's certificate and key and the lab's CA
//!   (mutual TLS: each side proves who it is).

use std::net::IpAddr;
use std::path::PathBuf;

use serde::Deserialize;

use crate::msg::HOST_LEN;

/// One `[hosts.<name>]` table.
#[derive(Debug, Clone, Deserialize, serde::Serialize)]
#[serde(deny_unknown_fields)]
pub struct HostEntry {
    /// The endpoint this host's bridge listens on; the other hosts' bridges connect to it.
    pub zenoh: String,
    /// Where the other hosts connect to reach this one, when that is not `zenoh` (a port
    /// forward, NAT, or a test's relay). Same rules as `zenoh`.
    #[serde(default)]
    pub reach: Option<String>,
    /// The second endpoint this host's bridge listens on, for frames only (capture -> warp,
    /// warp -> regress), when frames cross to or from this host: a frame goes over a
    /// connection of its own, so a control vector never waits in a socket behind one (Zenoh's
    /// priorities order its own queues, not the bytes a socket already holds). Needed exactly
    /// when frames cross; same rules as `zenoh`.
    #[serde(default)]
    pub frames: Option<String>,
    /// Where the other hosts connect for `frames`, when that is not `frames` (as `reach`).
    #[serde(default)]
    pub frames_reach: Option<String>,
    /// The CPU priority of this host's frames lane (the bridge's process that carries
    /// frames), as written: `"idle"` or a nice value 0 to 19, checked when the config is read
    /// ([`RawFramesPriority::check`]); [`FRAMES_PRIORITY_DEFAULT`] when unset.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub frames_priority: Option<RawFramesPriority>,
    /// Refused (kept so that an old config gets a reason, not "unknown field"): a router
    /// relays every host's traffic under its own single identity, so the access control could
    /// no longer tell which host may publish or answer what. Hosts connect directly; `reach`
    /// covers port forwards and NAT.
    #[serde(default)]
    pub router: Option<String>,
    /// PEM files for `tls/` endpoints: the lab's CA, this host's certificate and its key.
    #[serde(default)]
    pub tls_ca: Option<PathBuf>,
    /// This host's certificate (PEM), signed by the lab's CA (`tls_ca`).
    #[serde(default)]
    pub tls_cert: Option<PathBuf>,
    /// The private key of `tls_cert` (PEM).
    #[serde(default)]
    pub tls_key: Option<PathBuf>,
    /// Read-only identities (monitoring tools; certificate common names on a TLS set, made by
    /// x2c with the set's credentials on loopback) that may subscribe to telemetry, ticks and
    /// events through this host's bridge, and nothing else. A monitor never has a host's name.
    #[serde(default)]
    pub monitors: Vec<String>,
}

/// How the frames lane's process yields the CPU to everything else on its host
/// (`[hosts.<name>] frames_priority`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FramesPriority {
    /// Linux's `SCHED_IDLE`: below every nice value. A waking thread of any other policy takes
    /// the core from it at once (the kernel's wake-up preemption does not make a normal
    /// thread wait out an idle one's slice, as it can a nice 19 one's), and it runs on a core
    /// nothing else wants. Any process may lower itself to it, as to any nice value.
    Idle,
    /// A nice value, 0 (frames compete with everything on equal terms) to 19.
    Nice(i32),
}

/// The frames lane's priority where a host's `frames_priority` is unset: `SCHED_IDLE`. On a
/// core that both want, a control vector's threads then take it from a frame's at once, and a
/// frame's work gets the core whenever nothing else wants it. `x2c bench hosts` on this
/// project's 2-core machine (BENCHMARKS, issue 31), vectors sent just after a frame: their p99
/// was 1.31 x the paced p99 with both lanes in one process (median of 13 runs), 1.10-1.83 x
/// with the frames lane's process at nice 0, 5, 10 and 15, 0.88 x (median of 6) and then
/// 1.11 x (median of 8) at nice 19, and 0.85 x under `SCHED_IDLE` (8 runs interleaved with
/// those 8: the put of the vector beside a frame p99 213 us against 463, in every run lower).
/// The cost: on a host whose every core is busy with other work, the frames lane gets almost
/// nothing (by the kernel's weights, 3 against 1024, about 0.3 % of a core beside one busy
/// thread of nice 0, where 30 fps of 512x512 frames need ~3 % here); such a host sets a nice
/// value, 0 making frames equal to everything else.
pub const FRAMES_PRIORITY_DEFAULT: FramesPriority = FramesPriority::Idle;

/// `frames_priority` as the config file has it: a word or a number, checked by
/// [`RawFramesPriority::check`] when the config is read (`config::hosts`), so that its error
/// names the file, line and key like every other.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize)]
#[serde(untagged)]
pub enum RawFramesPriority {
    /// Only `"idle"` is one.
    Word(String),
    /// Only 0 to 19 is one.
    Nice(i64),
}

/// By hand rather than serde's untagged enum, whose error for a value of another type (a
/// float, a table) names the Rust enum instead of what the key takes.
impl<'de> Deserialize<'de> for RawFramesPriority {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        struct Visitor;
        impl serde::de::Visitor<'_> for Visitor {
            type Value = RawFramesPriority;
            fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
                f.write_str("\"idle\" or a nice value from 0 to 19")
            }
            fn visit_str<E: serde::de::Error>(self, v: &str) -> Result<Self::Value, E> {
                Ok(RawFramesPriority::Word(v.to_string()))
            }
            fn visit_i64<E: serde::de::Error>(self, v: i64) -> Result<Self::Value, E> {
                Ok(RawFramesPriority::Nice(v))
            }
            fn visit_u64<E: serde::de::Error>(self, v: u64) -> Result<Self::Value, E> {
                Ok(RawFramesPriority::Nice(
                    i64::try_from(v).unwrap_or(i64::MAX),
                ))
            }
        }
        d.deserialize_any(Visitor)
    }
}

/// Why a `frames_priority` names no priority. Permanent: a restart cannot fix it, so every
/// command exits 78 on it ([`crate::exit::is_permanent`]; the config check wraps its text in
/// a `ConfigError` with the file, line and key).
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum FramesPriorityError {
    /// A word other than `"idle"`.
    #[error("\"{0}\" is not one: {FRAMES_PRIORITY_IS}")]
    NotAPolicy(String),
    /// A number outside 0-19 (a raise, or beyond the lowest nice value).
    #[error("{0} is not one: {FRAMES_PRIORITY_IS}")]
    NotANice(i64),
}

/// What `frames_priority` takes, for its errors.
const FRAMES_PRIORITY_IS: &str = "a frames priority is \"idle\" (SCHED_IDLE, the default: frames yield the CPU to everything) or a nice value from 0 (frames compete with everything on equal terms) to 19: a bridge may only lower its frames lane's priority";

impl RawFramesPriority {
    /// The priority this names, or why it names none.
    pub fn check(&self) -> Result<FramesPriority, FramesPriorityError> {
        match self {
            RawFramesPriority::Word(w) if w == "idle" => Ok(FramesPriority::Idle),
            RawFramesPriority::Nice(n) if (0..=19).contains(n) => {
                Ok(FramesPriority::Nice(*n as i32))
            }
            RawFramesPriority::Word(w) => Err(FramesPriorityError::NotAPolicy(w.clone())),
            RawFramesPriority::Nice(n) => Err(FramesPriorityError::NotANice(*n)),
        }
    }
}

impl HostEntry {
    /// A host whose bridge listens on `zenoh` (checked when the config is read), every other
    /// key at its default: no `reach`, no `frames`, no TLS files, no monitors.
    pub fn at(zenoh: &str) -> HostEntry {
        HostEntry {
            zenoh: zenoh.to_string(),
            reach: None,
            frames: None,
            frames_reach: None,
            frames_priority: None,
            router: None,
            tls_ca: None,
            tls_cert: None,
            tls_key: None,
            monitors: Vec::new(),
        }
    }
}

/// A checked Zenoh endpoint.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Endpoint {
    /// `tls/` (mutual TLS); false for `tcp/`, which is only accepted on loopback.
    pub tls: bool,
    /// A host name or an IP address (without the brackets of an IPv6 one).
    pub host: String,
    /// 1..=65535.
    pub port: u16,
}

impl std::fmt::Display for Endpoint {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let proto = if self.tls { "tls" } else { "tcp" };
        if self.host.contains(':') {
            write!(f, "{proto}/[{}]:{}", self.host, self.port)
        } else {
            write!(f, "{proto}/{}:{}", self.host, self.port)
        }
    }
}

fn is_loopback(host: &str) -> bool {
    host == "localhost" || host.parse::<IpAddr>().is_ok_and(|ip| ip.is_loopback())
}

/// Parses `tcp/<ip>:<port>` or `tls/<host>:<port>` and applies the loopback rule.
pub fn parse_endpoint(s: &str) -> Result<Endpoint, String> {
    let (proto, rest) = s
        .split_once('/')
        .ok_or_else(|| format!("{s:?} is not `tcp/<ip>:<port>` or `tls/<host>:<port>`"))?;
    let tls = match proto {
        "tcp" => false,
        "tls" => true,
        other => {
            return Err(format!(
                "{s:?}: transport `{other}` is not supported (tcp on loopback, or tls)"
            ))
        }
    };
    let (host, port) = rest
        .rsplit_once(':')
        .ok_or_else(|| format!("{s:?} has no `:<port>`"))?;
    let host = host.trim_start_matches('[').trim_end_matches(']');
    let port: u16 = port
        .parse()
        .map_err(|_| format!("{s:?}: port `{port}` is not a number in 1..=65535"))?;
    if port == 0 || host.is_empty() {
        return Err(format!("{s:?} needs a host and a port in 1..=65535"));
    }
    if !tls && !is_loopback(host) {
        return Err(format!(
            "{s:?}: plain tcp is accepted on loopback only (127.0.0.1, ::1); across a network use `tls/{host}:{port}` with tls_ca, tls_cert and tls_key, so that nobody else can drive the robot or read the camera"
        ));
    }
    Ok(Endpoint {
        tls,
        host: host.to_string(),
        port,
    })
}

/// Why a reset is refused anywhere but on the actuator's host: a reset sets the robot moving
/// again, and only a person who can see it may decide that. The e-stop itself is taken from
/// any host.
pub fn reset_refusal(robot_host: &str) -> String {
    format!(
        "reset only on host {robot_host}, where a person can see the robot: run `x2c estop --reset --host {robot_host}` there"
    )
}

/// Why a host name (`--host`, a `[hosts]` key, a monitor's name) is refused. Permanent: a
/// restart cannot fix it, so every command exits 78 on it ([`crate::exit::is_permanent`]).
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum HostError {
    /// The name breaks the naming rule (it becomes part of Zenoh keys and shared-memory files).
    #[error("host name {0:?} must be 1-{HOST_LEN} characters of a-z, 0-9, '-', '_'")]
    BadName(String),
    /// `--host` was given for a config without `[hosts]`.
    #[error("--host {0}: this config has no [hosts] table (everything runs on one host)")]
    NotMultiHost(String),
    /// A multi-host config needs to know which host this machine is.
    #[error("this config spreads the stages over several hosts; name this one with --host ({})", .0.join(", "))]
    Unnamed(Vec<String>),
    /// `--host` names no host of the config.
    #[error("--host {host}: no such host in [hosts] ({})", .hosts.join(", "))]
    Unknown {
        /// The name given.
        host: String,
        /// The config's hosts, sorted.
        hosts: Vec<String>,
    },
}

/// Checks a host name: it becomes part of Zenoh keys and shared-memory file names.
pub fn validate_host_name(s: &str) -> Result<(), HostError> {
    let ok = !s.is_empty()
        && s.len() <= HOST_LEN
        && s.chars()
            .all(|c| c.is_ascii_lowercase() || c.is_ascii_digit() || c == '-' || c == '_');
    if ok {
        Ok(())
    } else {
        Err(HostError::BadName(s.to_string()))
    }
}
