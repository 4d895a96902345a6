//! The Zenoh session of a host's bridge: endpoints, mutual TLS, the access control, sizes and
//! the lease; and the count of connections Zenoh refused.
//!
//! Each host's bridge listens on its own `[hosts]` endpoint and connects to the other hosts'
//! (`reach` when set) whose names sort after its own (`dials`: one connection per pair); multicast and gossip scouting are off, so only configured endpoints
//! are ever used. Every connection is authenticated: `tls/` endpoints with mutual TLS and the
//! lab's certificates; `tcp/` endpoints (loopback only) with a user name and password per
//! identity that x2c makes for the set (`credentials`: why not TLS there, and who dials whom).
//! Zenoh retries a lost connection with back-off by itself.
//!
//! Two sessions per bridge where frames cross, one per [`Lane`], each in a process of its own
//! (`crate::lane`: Zenoh's workers are a process's): the control session on the host's
//! `zenoh` endpoint carries everything but frames; the frames session on its `frames`
//! endpoint carries frames and their credits. Zenoh's priorities order what waits in its own
//! queues, not the bytes a socket already holds, so on one connection a vector queued behind
//! a 786 KB frame waited for the rest of the frame to leave; on two it goes out at once. (Zenoh's
//! own answer, two links of one session by priority range, was tried first, on branch
//! `multilink-wip`: a two-host run lost an advisory message as the second link joined.)

use std::path::PathBuf;
use std::sync::atomic::{AtomicU32, Ordering};
use std::sync::{Arc, Mutex};

use anyhow::{Context, Result};
use x2c_shared::config::PipelineConfig;

use crate::plan::{Lane, Payload, Plan};
use crate::topology;

/// Zenoh link lease: a silent peer (cable pulled, host dead) is declared gone after this, and
/// its reconnection starts.
pub const LEASE_MS: u64 = 3000;
/// The variable Zenoh reads its worker pools' sizes from, once, when it first starts one.
pub const ZENOH_RUNTIME_ENV: &str = "ZENOH_RUNTIME";
/// A bridge's Zenoh worker pools: one runtime with one worker for everything (receive,
/// transmit, accept, network), where Zenoh's default is five runtimes and six workers. A
/// bridge's traffic is a few small messages and at most one frame at a time, which one worker
/// carries; with one worker a message's transmission, its reception and the callback that
/// delivers it run on the thread the socket woke, not on a second one woken in turn.
/// `x2c bench hosts`, this machine, release: idle wake-ups 187 -> 110 a second per bridge, CPU
/// idle 2.1 -> 1.5 % of a core for both, Zenoh alone's paced vector p50 275 -> 169 us (BENCHMARKS,
/// issue 31). Blocking calls made on that worker (a `wait()` in a callback) hand its core to
/// another thread of the same runtime (Tokio's `block_in_place`), so one worker does not
/// deadlock. A lab can set `ZENOH_RUNTIME` itself; the bridge then leaves it alone.
pub const ZENOH_RUNTIME: &str =
    "(rx: (handover: app), tx: (handover: app), acc: (handover: app), net: (handover: app), app: (worker_threads: 1))";
/// Batches (64 KB each) in the transmit queue of the frames' priority (`DataLow`): a 512x512
/// frame is 12 batches, so the whole frame fits (16 is Zenoh's most) and its `put` returns
/// without waiting for the link. Zenoh's default, 2, made the sending stream's thread block
/// and wake about ten times per frame (and Zenoh's worker as often).
const FRAME_QUEUE_BATCHES: usize = 16;
/// Room for Zenoh's own framing and our attachment beside the largest payload.
const MESSAGE_OVERHEAD: usize = 4096;

/// Sets one key of a Zenoh configuration from a JSON value.
pub fn set(z: &mut zenoh::Config, key: &str, value: serde_json::Value) -> Result<()> {
    z.insert_json5(key, &value.to_string())
        .map_err(|e| anyhow::anyhow!("zenoh config {key}: {e}"))
}

/// A TLS identity: the lab's CA, the certificate (common name = the identity) and its key.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TlsFiles {
    pub ca: PathBuf,
    pub cert: PathBuf,
    pub key: PathBuf,
}

/// How one identity of the set authenticates.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Identity {
    /// `tls/` sets: mutual TLS.
    Tls(TlsFiles),
    /// `tcp/` sets (loopback): a user name and password.
    Login(crate::credentials::Login),
}

/// Where `name`'s identity is: the lab's files for a `tls/` set, the set's login for a
/// loopback set (made now if missing).
pub fn identity_of(cfg: &PipelineConfig, name: &str) -> Result<Identity> {
    if !topology::is_tls(cfg) {
        return Ok(Identity::Login(crate::credentials::login(cfg, name)?));
    }
    let entry = cfg.hosts.get(name).with_context(|| {
        format!(
            "{name} is not a host of the set: on a tls/ set a monitor brings the lab's certificate"
        )
    })?;
    let path = |p: &Option<PathBuf>| {
        p.as_ref()
            .map(|p| cfg.base_dir().join(p))
            .unwrap_or_default()
    };
    Ok(Identity::Tls(TlsFiles {
        ca: path(&entry.tls_ca),
        cert: path(&entry.tls_cert),
        key: path(&entry.tls_key),
    }))
}

/// The largest message a lane of the set carries, plus room for Zenoh's framing: what a
/// bridge accepts from a link (Zenoh's default is 1 GiB). Frames go on the frames lane only,
/// so the control lane's bound is the preview's.
pub fn max_message_size(cfg: &PipelineConfig, lane: Lane) -> usize {
    let largest_payload = match lane {
        Lane::Control => std::mem::size_of::<x2c_shared::msg::PreviewMsg>(),
        Lane::Frames => cfg
            .host_names()
            .iter()
            .flat_map(|h| Plan::new(cfg, h).data_out)
            .map(|s| match s.payload {
                Payload::Frames { max_bytes } => {
                    max_bytes + std::mem::size_of::<x2c_shared::msg::FrameHeader>()
                }
                _ => 0,
            })
            .max()
            .unwrap_or(0),
    };
    largest_payload + MESSAGE_OVERHEAD
}

/// The authentication part of a session's config for `id`.
pub fn set_identity(z: &mut zenoh::Config, id: &Identity) -> Result<()> {
    match id {
        Identity::Tls(t) => {
            let s = |p: &PathBuf| serde_json::Value::from(p.display().to_string());
            set(z, "transport/link/tls/root_ca_certificate", s(&t.ca))?;
            set(z, "transport/link/tls/listen_certificate", s(&t.cert))?;
            set(z, "transport/link/tls/listen_private_key", s(&t.key))?;
            set(z, "transport/link/tls/connect_certificate", s(&t.cert))?;
            set(z, "transport/link/tls/connect_private_key", s(&t.key))?;
            set(z, "transport/link/tls/enable_mtls", true.into())
        }
        Identity::Login(l) => {
            set(z, "id", l.zid().into())?;
            set(z, "transport/auth/usrpwd/user", l.user.clone().into())?;
            set(
                z,
                "transport/auth/usrpwd/password",
                l.password.clone().into(),
            )?;
            set(
                z,
                "transport/auth/usrpwd/dictionary_file",
                l.users_file.display().to_string().into(),
            )
        }
    }
}

/// The Zenoh configuration of `host`'s control session (see the module docs).
pub fn zenoh_config(cfg: &PipelineConfig, host: &str) -> Result<zenoh::Config> {
    let me = cfg
        .endpoint_of(host)
        .with_context(|| format!("host {host}: no such host, or a bad endpoint"))?;
    let connect: Vec<String> = cfg
        .host_names()
        .into_iter()
        .filter(|h| topology::dials(host, h))
        .filter_map(|h| cfg.reach_of(h))
        .map(|e| e.to_string())
        .collect();
    lane_config(cfg, host, Lane::Control, &me, &connect)
}

/// The Zenoh configuration of `host`'s frames session: its `frames` endpoint, dialling the
/// `frames` endpoints of the hosts it exchanges frames with (the same who-dials-whom rule);
/// `None` where no frames cross to or from `host`.
pub fn frames_config(cfg: &PipelineConfig, host: &str) -> Result<Option<zenoh::Config>> {
    let peers = cfg.frame_peers_of(host);
    if peers.is_empty() {
        return Ok(None);
    }
    let me = cfg.frames_endpoint_of(host).with_context(|| {
        format!("host {host}: frames cross here, and it has no `frames` endpoint")
    })?;
    let connect: Vec<String> = peers
        .iter()
        .filter(|h| topology::dials(host, h))
        .filter_map(|h| cfg.frames_reach_of(h))
        .map(|e| e.to_string())
        .collect();
    lane_config(cfg, host, Lane::Frames, &me, &connect).map(Some)
}

/// One lane's session: both lanes authenticate the same identity the same way and apply the
/// same access control (a key's rights do not depend on the lane it arrives on); each has its
/// own message bound, and the frames lane a transmit queue that holds a whole frame.
///
/// On a loopback set both sessions of a host present the same Zenoh id (the one its peers
/// derive from its password, which the access control names a dialled peer by): that is
/// safe because the two lanes never meet (each connects only to the other hosts' endpoints
/// of its own lane, scouting is off), so no Zenoh network holds the id twice.
fn lane_config(
    cfg: &PipelineConfig,
    host: &str,
    lane: Lane,
    me: &x2c_shared::hosts::Endpoint,
    connect: &[String],
) -> Result<zenoh::Config> {
    let mut z = zenoh::Config::default();
    set(&mut z, "mode", "peer".into())?;
    set(
        &mut z,
        "listen/endpoints",
        serde_json::json!([me.to_string()]),
    )?;
    set(&mut z, "connect/endpoints", serde_json::json!(connect))?;
    set(&mut z, "scouting/multicast/enabled", false.into())?;
    set(&mut z, "scouting/gossip/enabled", false.into())?;
    set(&mut z, "transport/link/tx/lease", LEASE_MS.into())?;
    if lane == Lane::Frames {
        set(
            &mut z,
            "transport/link/tx/queue/size/data_low",
            FRAME_QUEUE_BATCHES.into(),
        )?;
    }
    set(
        &mut z,
        "transport/link/rx/max_message_size",
        max_message_size(cfg, lane).into(),
    )?;
    set_identity(&mut z, &identity_of(cfg, host)?)?;
    set(
        &mut z,
        "access_control",
        crate::acl::access_control(cfg, host)?,
    )?;
    Ok(z)
}

/// Counts the connections Zenoh refused at connect. Zenoh says so only in its log (the TLS
/// acceptor's warning; the session handshake's lines), so this layer of the bridge's
/// `tracing` subscriber reads those events, whatever `RUST_LOG` lets through to stderr.
#[derive(Clone, Default)]
pub struct Refusals {
    pub count: Arc<AtomicU32>,
    pub last: Arc<Mutex<String>>,
}

impl Refusals {
    pub fn count(&self) -> u32 {
        self.count.load(Ordering::Relaxed)
    }
    /// Why the newest one was refused.
    pub fn last(&self) -> String {
        self.last.lock().map(|s| s.clone()).unwrap_or_default()
    }
}

struct Message(String);

impl tracing::field::Visit for Message {
    fn record_debug(&mut self, field: &tracing::field::Field, value: &dyn std::fmt::Debug) {
        if field.name() == "message" {
            self.0 = format!("{value:?}");
        }
    }
}

impl<S: tracing::Subscriber> tracing_subscriber::Layer<S> for Refusals {
    fn on_event(
        &self,
        event: &tracing::Event<'_>,
        _ctx: tracing_subscriber::layer::Context<'_, S>,
    ) {
        let mut m = Message(String::new());
        event.record(&mut m);
        // The TLS acceptor logs a failed handshake with advice about file limits that does
        // not apply; only the reason is kept.
        let why = m.0.split(". Hint:").next().unwrap_or_default().to_string();
        let tls_accept = event.metadata().target().starts_with("zenoh_link_tls")
            && m.0.contains("Hint: increase the system open file limit");
        // Zenoh's own handshake: a missing or wrong login is a debug line naming the
        // user/password extension; other refusals are errors (a duplicate link between two
        // peers is only a debug line, and no refusal).
        let handshake = event
            .metadata()
            .target()
            .starts_with("zenoh_transport::unicast::establishment::accept")
            && (*event.metadata().level() == tracing::Level::ERROR || m.0.contains("UsrPwd"));
        if tls_accept || handshake {
            self.count.fetch_add(1, Ordering::Relaxed);
            if let Ok(mut l) = self.last.lock() {
                *l = why;
            }
        }
    }
}

impl Refusals {
    /// This counter as a layer with its own filter (it must not decide for the log's layer).
    pub fn layer(
        &self,
    ) -> impl tracing_subscriber::Layer<tracing_subscriber::Registry> + Send + Sync + 'static {
        use tracing_subscriber::Layer;
        self.clone()
            .with_filter(tracing_subscriber::filter::filter_fn(refusal_site))
    }
}

fn refusal_site(meta: &tracing::Metadata<'_>) -> bool {
    let t = meta.target();
    (t.starts_with("zenoh_link_tls") && *meta.level() <= tracing::Level::WARN)
        || (t.starts_with("zenoh_transport::unicast::establishment::accept")
            && *meta.level() <= tracing::Level::DEBUG)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_loopback_set_logs_in_dials_one_way_and_bounds_its_messages() {
        let dir = std::env::temp_dir().join(format!("x2c-session-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).expect("dir");
        let mut cfg =
            PipelineConfig::parse(crate::plan::tests::TWO, &dir.join("h2.toml")).expect("config");
        cfg.source_path = Some(dir.join("h2.toml"));
        let robot = zenoh_config(&cfg, "robot").expect("config");
        let listen = robot.get_json("listen/endpoints").expect("listen");
        assert!(listen.contains("tcp/127.0.0.1:17448"), "{listen}");
        // robot < vision: the robot dials, the vision host only listens.
        let connect = robot.get_json("connect/endpoints").expect("connect");
        assert!(connect.contains("tcp/127.0.0.1:17447"), "{connect}");
        let vision = zenoh_config(&cfg, "vision").expect("config");
        assert_eq!(vision.get_json("connect/endpoints").expect("connect"), "[]");
        let user = robot.get_json("transport/auth/usrpwd/user").expect("user");
        assert_eq!(user, "\"robot\"");
        assert!(dir.join("h2.credentials/users").exists());
        let max: usize = robot
            .get_json("transport/link/rx/max_message_size")
            .expect("max")
            .parse()
            .expect("number");
        // The control lane: the preview is its largest message.
        assert_eq!(
            max,
            std::mem::size_of::<x2c_shared::msg::PreviewMsg>() + 4096
        );
        let acl = robot
            .get_json("access_control/default_permission")
            .expect("acl");
        assert!(acl.contains("deny"));
    }

    #[test]
    fn frames_get_a_session_of_their_own_on_the_frames_endpoints() {
        let dir = std::env::temp_dir().join(format!("x2c-session-f-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).expect("dir");
        let mut cfg = PipelineConfig::parse(&crate::plan::tests::split(), &dir.join("h2.toml"))
            .expect("config");
        cfg.source_path = Some(dir.join("h2.toml"));
        let robot = frames_config(&cfg, "robot")
            .expect("config")
            .expect("frames cross");
        let vision = frames_config(&cfg, "vision")
            .expect("config")
            .expect("frames cross");
        assert_eq!(
            robot.get_json("listen/endpoints").expect("listen"),
            r#"["tcp/127.0.0.1:17458"]"#
        );
        // The same who-dials-whom as the control lane, to the other host's frames endpoint.
        assert_eq!(
            robot.get_json("connect/endpoints").expect("connect"),
            r#"["tcp/127.0.0.1:17457"]"#
        );
        assert_eq!(vision.get_json("connect/endpoints").expect("connect"), "[]");
        let control = zenoh_config(&cfg, "robot").expect("config");
        assert_eq!(
            control.get_json("connect/endpoints").expect("connect"),
            r#"["tcp/127.0.0.1:17447"]"#
        );
        // Same identity, same access control on both lanes.
        for key in ["id", "transport/auth/usrpwd/user", "access_control/rules"] {
            assert_eq!(
                robot.get_json(key).expect(key),
                control.get_json(key).expect(key)
            );
        }
        // A frame fits the frames lane only; the control lane takes the preview at most.
        let max = |z: &zenoh::Config| -> usize {
            z.get_json("transport/link/rx/max_message_size")
                .expect("max")
                .parse()
                .expect("number")
        };
        let frame = 512 * 512 * 3 + std::mem::size_of::<x2c_shared::msg::FrameHeader>();
        assert_eq!(max(&robot), frame + MESSAGE_OVERHEAD);
        assert_eq!(
            max(&control),
            std::mem::size_of::<x2c_shared::msg::PreviewMsg>() + MESSAGE_OVERHEAD
        );
        assert_eq!(
            robot
                .get_json("transport/link/tx/queue/size/data_low")
                .expect("queue"),
            FRAME_QUEUE_BATCHES.to_string()
        );
        // No frames cross the shipped set: no frames session.
        let two =
            PipelineConfig::parse(crate::plan::tests::TWO, &dir.join("h2.toml")).expect("config");
        assert!(frames_config(&two, "robot").expect("config").is_none());
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn a_tls_set_dials_one_way_too() {
        let text = crate::plan::tests::TWO
            .replace(
                "zenoh = \"tcp/127.0.0.1:17447\"",
                "zenoh = \"tls/127.0.0.1:17447\"\ntls_ca = \"ca.pem\"\ntls_cert = \"vision.pem\"\ntls_key = \"vision.key\"",
            )
            .replace(
                "zenoh = \"tcp/127.0.0.1:17448\"",
                "zenoh = \"tls/127.0.0.1:17448\"\ntls_ca = \"ca.pem\"\ntls_cert = \"robot.pem\"\ntls_key = \"robot.key\"",
            );
        assert!(text.contains("tls/127.0.0.1:17447") && text.contains("tls/127.0.0.1:17448"));
        let cfg = PipelineConfig::parse(&text, std::path::Path::new("/t/h2.toml")).expect("config");
        assert!(topology::is_tls(&cfg));
        let robot = zenoh_config(&cfg, "robot").expect("config");
        let connect = robot.get_json("connect/endpoints").expect("connect");
        assert!(connect.contains("tls/127.0.0.1:17447"), "{connect}");
        let vision = zenoh_config(&cfg, "vision").expect("config");
        assert_eq!(vision.get_json("connect/endpoints").expect("connect"), "[]");
        assert!(vision
            .get_json("transport/link/tls/enable_mtls")
            .expect("mtls")
            .contains("true"));
    }
}
