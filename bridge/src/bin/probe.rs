//! `x2c-probe`: connects to a set's Zenoh endpoint as a client, the way any machine on the lab
//! network could, and reports what it could do: publish control vectors (`--put`) or receive
//! what the set carries (`--sub`). With `--cert`/`--key` it presents a certificate; without, it
//! has none. The bridges' TLS and access control must turn both away unless the identity is
//! one of the set's hosts. Prints one JSON object.

use std::path::PathBuf;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Duration;

use clap::Parser;
use zenoh::Wait;

#[derive(Debug, Parser)]
#[command(name = "x2c-probe")]
struct Args {
    /// The endpoint to connect to (`tls/127.0.0.1:17448`).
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
    /// Publish this many hostile control vectors on this key (stream id 0xBAD).
    #[arg(long)]
    put: Option<String>,
    #[arg(long, default_value_t = 50)]
    count: u32,
    /// Subscribe to this key and count what arrives.
    #[arg(long)]
    sub: Option<String>,
    /// How long to listen (and to spread the puts over).
    #[arg(long, default_value_t = 2000)]
    for_ms: u64,
}

fn config(a: &Args) -> anyhow::Result<zenoh::Config> {
    let mut z = zenoh::Config::default();
    let set = x2c_bridge::set;
    set(&mut z, "mode", "client".into())?;
    set(&mut z, "connect/endpoints", serde_json::json!([a.connect]))?;
    set(&mut z, "scouting/multicast/enabled", false.into())?;
    set(&mut z, "scouting/gossip/enabled", false.into())?;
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
    let report = match run(&a) {
        Ok(r) => r,
        Err(e) => serde_json::json!({"connected": false, "error": format!("{e:#}")}),
    };
    println!("{report}");
}

fn run(a: &Args) -> anyhow::Result<serde_json::Value> {
    let session = zenoh::open(config(a)?)
        .wait()
        .map_err(|e| anyhow::anyhow!("connecting to {}: {e}", a.connect))?;
    let received = Arc::new(AtomicU64::new(0));
    let r = received.clone();
    let _sub = match &a.sub {
        Some(k) => Some(
            session
                .declare_subscriber(k.clone())
                .callback(move |_| {
                    r.fetch_add(1, Ordering::Relaxed);
                })
                .wait()
                .map_err(|e| anyhow::anyhow!("subscribing: {e}"))?,
        ),
        None => None,
    };
    let mut put = 0u32;
    let gap = Duration::from_millis(a.for_ms / u64::from(a.count.max(1)));
    let tick = crossbeam_channel::tick(gap.max(Duration::from_millis(1)));
    let start = std::time::Instant::now();
    let want = if a.put.is_some() { a.count } else { 0 };
    while put < want || start.elapsed() < Duration::from_millis(a.for_ms) {
        let _ = tick.recv();
        if let (Some(k), true) = (&a.put, put < want) {
            let m = hostile(u64::from(put));
            let meta = x2c_bridge::wire::Meta {
                epoch: 0xBAD,
                seq: u64::from(put) + 1,
                sent_ns: 0,
            };
            if session
                .put(k.clone(), x2c_shared::msg::as_bytes(&m).to_vec())
                .attachment(meta.encode())
                .wait()
                .is_ok()
            {
                put += 1;
            }
        }
    }
    let peers =
        session.info().routers_zid().wait().count() + session.info().peers_zid().wait().count();
    let out = serde_json::json!({
        "connected": true,
        "peers": peers,
        "put": put,
        "received": received.load(Ordering::Relaxed),
    });
    let _ = session.close().wait();
    Ok(out)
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
