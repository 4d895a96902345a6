//! `x2c-probe`: connects to a set's Zenoh endpoint as a client, the way any process on the
//! robot's PC or the lab network could, and reports what it could do: publish (`--put`),
//! receive (`--sub`), answer queries for a key (`--queryable`) or ask one (`--get`). Whatever
//! it sends is marked (a control vector of stream id 0xBAD, every value out of range), and
//! whatever it receives is counted, marked or not. It presents what it is given: a
//! certificate (`--cert`/`--key`, TLS), a login (`--user`/`--password`, loopback TCP), or one
//! of the set's identities (`--identity NAME --config C`); or nothing at all. The bridges'
//! authentication and access control must turn it away unless the identity may do what it
//! tries. Prints one JSON object.

use std::path::PathBuf;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Duration;

use clap::Parser;
use zenoh::Wait;

#[derive(Debug, Parser)]
#[command(name = "x2c-probe")]
struct Args {
    /// The endpoint to connect to (`tls/127.0.0.1:17448`; `tcp/...` for plain TCP).
    #[arg(long)]
    connect: String,
    /// The CA to trust the server with.
    #[arg(long)]
    ca: Option<PathBuf>,
    /// This client's certificate and key (mutual TLS).
    #[arg(long, requires = "key")]
    cert: Option<PathBuf>,
    #[arg(long)]
    key: Option<PathBuf>,
    /// Present this identity of the set instead (a host or a monitor; with --config).
    #[arg(long, requires = "config")]
    identity: Option<String>,
    #[arg(long)]
    config: Option<PathBuf>,
    /// Log in with this user name and password (loopback sets).
    #[arg(long, requires = "password")]
    user: Option<String>,
    #[arg(long)]
    password: Option<String>,
    /// Publish this many marked control vectors on this key, with the documented attachment.
    #[arg(long)]
    put: Option<String>,
    #[arg(long, default_value_t = 50)]
    count: u32,
    /// Subscribe to this key and count what arrives (and what of it is marked).
    #[arg(long)]
    sub: Option<String>,
    /// Declare a queryable on this key that answers with a marked reply.
    #[arg(long)]
    queryable: Option<String>,
    /// Query this key `count` times and count the replies (and the marked ones).
    #[arg(long)]
    get: Option<String>,
    /// How long to listen (and to spread the puts and queries over).
    #[arg(long, default_value_t = 2000)]
    for_ms: u64,
}

fn config(a: &Args) -> anyhow::Result<zenoh::Config> {
    let mut z = zenoh::Config::default();
    let set = x2c_bridge::session::set;
    set(&mut z, "mode", "client".into())?;
    set(&mut z, "connect/endpoints", serde_json::json!([a.connect]))?;
    set(&mut z, "scouting/multicast/enabled", false.into())?;
    set(&mut z, "scouting/gossip/enabled", false.into())?;
    if let (Some(name), Some(c)) = (&a.identity, &a.config) {
        let cfg = x2c_shared::config::PipelineConfig::load(c)?;
        let id = x2c_bridge::session::identity_of(&cfg, name)?;
        x2c_bridge::session::set_identity(&mut z, &id)?;
        return Ok(z);
    }
    if let (Some(u), Some(p)) = (&a.user, &a.password) {
        set(&mut z, "transport/auth/usrpwd/user", u.clone().into())?;
        set(&mut z, "transport/auth/usrpwd/password", p.clone().into())?;
    }
    let s = |p: &Option<PathBuf>| p.as_ref().map(|p| p.display().to_string());
    if let Some(ca) = s(&a.ca) {
        set(&mut z, "transport/link/tls/root_ca_certificate", ca.into())?;
    }
    if let (Some(c), Some(k)) = (s(&a.cert), s(&a.key)) {
        set(&mut z, "transport/link/tls/connect_certificate", c.into())?;
        set(&mut z, "transport/link/tls/connect_private_key", k.into())?;
        set(&mut z, "transport/link/tls/enable_mtls", true.into())?;
    }
    Ok(z)
}

fn main() {
    x2c_shared::log::init(None);
    let a = Args::parse();
    x2c_shared::exit::main(
        tracing::Span::none(),
        |_| false,
        || {
            let report = match run(&a) {
                Ok(r) => r,
                Err(e) => serde_json::json!({"connected": false, "error": format!("{e:#}")}),
            };
            use std::io::Write;
            writeln!(std::io::stdout().lock(), "{report}").map_err(anyhow::Error::from)
        },
    );
}

/// Whether a payload is one this probe (or another) sent: it starts with stream id 0xBAD.
fn marked(b: &[u8]) -> bool {
    b.len() >= 8 && b[..8] == 0xBADu64.to_le_bytes()
}

fn run(a: &Args) -> anyhow::Result<serde_json::Value> {
    let session = zenoh::open(config(a)?)
        .wait()
        .map_err(|e| anyhow::anyhow!("connecting to {}: {e}", a.connect))?;
    let counter = || Arc::new(AtomicU64::new(0));
    let (received, marked_in, queries) = (counter(), counter(), counter());
    let (r, m) = (received.clone(), marked_in.clone());
    let _sub = match &a.sub {
        Some(k) => Some(
            session
                .declare_subscriber(k.clone())
                .callback(move |s| {
                    r.fetch_add(1, Ordering::Relaxed);
                    if marked(&s.payload().to_bytes()) {
                        m.fetch_add(1, Ordering::Relaxed);
                    }
                })
                .wait()
                .map_err(|e| anyhow::anyhow!("subscribing: {e}"))?,
        ),
        None => None,
    };
    let q = queries.clone();
    let _queryable = match &a.queryable {
        Some(k) => Some(
            session
                .declare_queryable(k.clone())
                .callback(move |query| {
                    q.fetch_add(1, Ordering::Relaxed);
                    let _ = query
                        .reply(
                            query.key_expr().clone(),
                            x2c_shared::msg::as_bytes(&hostile(0)).to_vec(),
                        )
                        .wait();
                })
                .wait()
                .map_err(|e| anyhow::anyhow!("declaring a queryable: {e}"))?,
        ),
        None => None,
    };
    let (mut put, mut replies, mut marked_replies) = (0u32, 0u64, 0u64);
    let gap = Duration::from_millis(a.for_ms / u64::from(a.count.max(1)));
    let tick = crossbeam_channel::tick(gap.max(Duration::from_millis(1)));
    let start = std::time::Instant::now();
    let want = if a.put.is_some() || a.get.is_some() {
        a.count
    } else {
        0
    };
    let mut sent = 0u32;
    while sent < want || start.elapsed() < Duration::from_millis(a.for_ms) {
        let _ = tick.recv();
        if sent >= want {
            continue;
        }
        sent += 1;
        if let Some(k) = &a.put {
            put += u32::from(put_hostile(&session, k, put));
        }
        if let Some(k) = &a.get {
            let (n, m) = get_once(&session, k, gap.max(Duration::from_millis(200)));
            replies += n;
            marked_replies += m;
        }
    }
    let peers =
        session.info().routers_zid().wait().count() + session.info().peers_zid().wait().count();
    let out = serde_json::json!({
        "connected": peers > 0,
        "peers": peers,
        "put": put,
        "received": received.load(Ordering::Relaxed),
        "marked": marked_in.load(Ordering::Relaxed),
        "queries": queries.load(Ordering::Relaxed),
        "replies": replies,
        "marked_replies": marked_replies,
    });
    let _ = session.close().wait();
    Ok(out)
}

/// One hostile control vector on `key`, with a credit header as a bridge would attach it;
/// true if Zenoh took it.
fn put_hostile(session: &zenoh::Session, key: &str, n: u32) -> bool {
    let m = hostile(u64::from(n));
    let meta = x2c_bridge::wire::Meta {
        epoch: 0xBAD,
        seq: u64::from(n) + 1,
        oldest: 1,
        sent_ns: x2c_shared::time::monotonic_ns(),
    };
    session
        .put(key.to_string(), x2c_shared::msg::as_bytes(&m).to_vec())
        .attachment(meta.encode())
        .wait()
        .is_ok()
}

/// One query on `key`: (replies, replies carrying this probe's mark).
fn get_once(session: &zenoh::Session, key: &str, timeout: Duration) -> (u64, u64) {
    let Ok(rx) = session
        .get(key.to_string())
        .consolidation(zenoh::query::ConsolidationMode::None)
        .timeout(timeout)
        .wait()
    else {
        return (0, 0);
    };
    let (mut replies, mut marked_replies) = (0, 0);
    while let Ok(reply) = rx.recv() {
        replies += 1;
        if reply
            .result()
            .is_ok_and(|s| marked(&s.payload().to_bytes()))
        {
            marked_replies += 1;
        }
    }
    (replies, marked_replies)
}

/// What an attacker would send: every value far out of range, a stamp 10 s ahead.
fn hostile(seq: u64) -> x2c_shared::msg::ControlMsg {
    x2c_shared::msg::ControlMsg {
        stream_id: 0xBAD,
        seq,
        capture_ns: x2c_shared::time::monotonic_ns() + 10_000_000_000,
        stages: Default::default(),
        values: [1e30; x2c_shared::schema::NUM_CONTROLS],
        valid_mask: x2c_shared::msg::ALL_VALID,
        flags: 0,
        model_id: [0; x2c_shared::msg::MODEL_ID_LEN],
    }
}
