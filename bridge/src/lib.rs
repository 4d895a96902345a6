//! `x2c-bridge`: one per host of a multi-host set. It carries, over Eclipse Zenoh, every
//! service whose producer and consumer sit on different hosts; inside a host iceoryx2 stays
//! the transport. The supervisor of each host (`x2c up --host NAME`) starts and supervises it
//! like a stage.
//!
//! Files: `plan` (what crosses, from the config), `wire` (the attachment and credit layouts),
//! `clock` (the peer clock offset), `streams` (the threads that move messages).
//!
//! Session: each host's bridge listens on its own `[hosts]` endpoint and connects to every
//! other host's (and to an optional router); multicast and gossip scouting are off, so only
//! configured endpoints are ever used. Zenoh retries a lost connection with back-off by
//! itself; the streams pick up where they were, counting what was lost in between.

pub mod clock;
pub mod plan;
pub mod streams;
pub mod swap;
pub mod wire;

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use x2c_shared::bus::Bus;
use x2c_shared::config::PipelineConfig;
use x2c_shared::exit::ConfigFault;
use x2c_shared::msg::{BridgeTelemetry, StageState};
use zenoh::qos::{CongestionControl, Priority};
use zenoh::Wait;

use crate::clock::{ClockView, Clocks, SYNC_UNCERTAINTY_NS};
use crate::plan::Plan;
use crate::streams::{Ctx, Stats};

/// How often each peer's clock is asked (faster until the first good estimate).
const CLOCK_PERIOD: Duration = Duration::from_millis(200);
const CLOCK_PERIOD_FAST: Duration = Duration::from_millis(20);
/// How often this bridge publishes its telemetry.
const TELEMETRY_PERIOD: Duration = Duration::from_millis(250);
/// Zenoh link lease: a silent peer (cable pulled, host dead) is declared gone after this, and
/// its reconnection starts.
const LEASE_MS: u64 = 3000;

#[derive(Debug, clap::Parser)]
#[command(
    name = "x2c-bridge",
    version,
    about = "Carries the services that cross hosts over Zenoh"
)]
pub struct Args {
    /// The pipeline config (with a [hosts] table).
    #[arg(long)]
    pub config: PathBuf,
    /// The host this bridge runs on.
    #[arg(long)]
    pub host: String,
    /// Start count from the supervisor.
    #[arg(long, default_value_t = 0)]
    pub generation: u32,
    /// The supervisor that started this bridge: control vectors are sent only from its
    /// regress child.
    #[arg(long)]
    pub supervisor_pid: Option<u32>,
    /// Testing: offset this bridge's view of its host's clock (only the bridge's), to play
    /// two machines whose monotonic clocks differ.
    #[arg(long, default_value_t = 0, allow_hyphen_values = true, hide = true)]
    pub clock_offset_ns: i64,
}

/// Sets one key of a Zenoh configuration from a JSON value.
pub fn set(z: &mut zenoh::Config, key: &str, value: serde_json::Value) -> Result<()> {
    z.insert_json5(key, &value.to_string())
        .map_err(|e| anyhow::anyhow!("zenoh config {key}: {e}"))
}

/// The Zenoh configuration of `host`'s session (see the module docs).
pub fn zenoh_config(cfg: &PipelineConfig, host: &str) -> Result<zenoh::Config> {
    let entry = cfg
        .hosts
        .get(host)
        .with_context(|| format!("no host {host} in [hosts]"))?;
    let me = cfg
        .endpoint_of(host)
        .with_context(|| format!("host {host}: bad endpoint"))?;
    let mut connect: Vec<String> = cfg
        .host_names()
        .into_iter()
        .filter(|h| *h != host)
        .filter_map(|h| cfg.reach_of(h))
        .map(|e| e.to_string())
        .collect();
    if let Some(r) = &entry.router {
        connect.push(r.clone());
    }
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
    if me.tls {
        let path = |p: &Option<PathBuf>| -> serde_json::Value {
            p.as_ref()
                .map(|p| cfg.base_dir().join(p).display().to_string())
                .unwrap_or_default()
                .into()
        };
        set(
            &mut z,
            "transport/link/tls/root_ca_certificate",
            path(&entry.tls_ca),
        )?;
        set(
            &mut z,
            "transport/link/tls/listen_certificate",
            path(&entry.tls_cert),
        )?;
        set(
            &mut z,
            "transport/link/tls/listen_private_key",
            path(&entry.tls_key),
        )?;
        set(
            &mut z,
            "transport/link/tls/connect_certificate",
            path(&entry.tls_cert),
        )?;
        set(
            &mut z,
            "transport/link/tls/connect_private_key",
            path(&entry.tls_key),
        )?;
        set(&mut z, "transport/link/tls/enable_mtls", true.into())?;
        set(&mut z, "access_control", access_control(cfg))?;
    }
    Ok(z)
}

/// Zenoh access control for a TLS set: everything is denied but what the hosts of `[hosts]`
/// (a certificate whose common name is the host's name, signed by the lab's CA) do on this
/// pipeline's keys, and, for `monitors` (common names of read-only identities), subscribing to
/// telemetry, ticks and events. `@<host>` chunks are verbatim in Zenoh (no wildcard matches them), so each
/// host's own keys are listed.
pub fn access_control(cfg: &PipelineConfig) -> serde_json::Value {
    let p = &cfg.pipeline.name;
    let hosts = cfg.host_names();
    let mut keys = vec![format!("x2c/{p}/**")];
    keys.extend(hosts.iter().map(|h| format!("x2c/{p}/@{h}/**")));
    // What a monitor may read: telemetry, the per-tick commands and the event logs; never
    // frames or the preview (in passthrough mode both show the person's face).
    let mut telemetry = vec![format!("x2c/{p}/telemetry/**"), format!("x2c/{p}/ticks")];
    telemetry.extend(hosts.iter().map(|h| format!("x2c/{p}/@{h}/telemetry/**")));
    telemetry.extend(hosts.iter().map(|h| format!("x2c/{p}/@{h}/events")));
    let monitors: Vec<String> = cfg
        .hosts
        .values()
        .flat_map(|h| h.monitors.iter().cloned())
        .collect();
    let mut rules = vec![serde_json::json!({
        "id": "hosts",
        "messages": ["put", "delete", "declare_subscriber", "query", "declare_queryable", "reply",
                     "liveliness_token", "declare_liveliness_subscriber", "liveliness_query"],
        "flows": ["egress", "ingress"],
        "permission": "allow",
        "key_exprs": keys,
    })];
    let mut subjects = vec![serde_json::json!({"id": "hosts", "cert_common_names": hosts})];
    let mut policies = vec![serde_json::json!({"rules": ["hosts"], "subjects": ["hosts"]})];
    if !monitors.is_empty() {
        // A monitor may ask for telemetry and be sent it; it may not publish anything.
        rules.push(serde_json::json!({
            "id": "monitor-subscribes",
            "messages": ["declare_subscriber"],
            "flows": ["ingress"],
            "permission": "allow",
            "key_exprs": telemetry.clone(),
        }));
        rules.push(serde_json::json!({
            "id": "monitor-receives",
            "messages": ["put"],
            "flows": ["egress"],
            "permission": "allow",
            "key_exprs": telemetry,
        }));
        subjects.push(serde_json::json!({"id": "monitors", "cert_common_names": monitors}));
        policies.push(serde_json::json!({
            "rules": ["monitor-subscribes", "monitor-receives"],
            "subjects": ["monitors"]
        }));
    }
    serde_json::json!({
        "enabled": true,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    })
}

/// Runs the bridge until SIGTERM/SIGINT.
pub fn run(args: Args) -> Result<()> {
    x2c_shared::runtime::install_signal_handlers();
    let cfg = PipelineConfig::load(&args.config).map_err(|e| ConfigFault::new(e.to_string()))?;
    x2c_shared::log::record_pipeline(&cfg.pipeline.name);
    if !cfg.is_multi_host() {
        return Err(ConfigFault::new(format!(
            "{}: no [hosts] table: a single-host set needs no bridge",
            args.config.display()
        ))
        .into());
    }
    cfg.check_host(Some(&args.host)).map_err(ConfigFault::new)?;
    let plan = Plan::new(&cfg, &args.host);
    let zc = zenoh_config(&cfg, &args.host).map_err(|e| ConfigFault::new(format!("{e:#}")))?;
    let session = zenoh::open(zc)
        .wait()
        .map_err(|e| anyhow::anyhow!("opening the Zenoh session on {}: {e}", args.host))?;
    let view = ClockView {
        inject_ns: args.clock_offset_ns,
    };
    let stats = Arc::new(Stats::default());
    let stop = Arc::new(AtomicBool::new(false));
    let clocks = Arc::new(Clocks::default());
    let ctx = Arc::new(Ctx {
        plan: plan.clone(),
        session: session.clone(),
        mode: cfg.pipeline.mode,
        block_timeout: Duration::from_millis(cfg.pipeline.block_timeout_ms),
        supervisor_pid: args.supervisor_pid,
        view,
        clocks: clocks.clone(),
        stats: stats.clone(),
        stop: stop.clone(),
        epoch: x2c_shared::time::monotonic_ns() ^ ((std::process::id() as u64) << 40) | 1,
        awaiting_consumers: std::sync::atomic::AtomicUsize::new(
            plan.data_out
                .iter()
                .filter(|s| s.delivery == plan::Delivery::Credited)
                .count(),
        ),
    });
    // This host's clock, for the other bridges' offset estimates. Answered in the callback
    // without waiting: a reply is one small message with the query's own QoS (which asks for
    // drop-if-congested at interactive priority).
    let _clock = session
        .declare_queryable(plan.clock_key(&plan.host))
        .callback(move |q| {
            let now = view.now_ns();
            let _ = q
                .reply(q.key_expr().clone(), now.to_le_bytes().to_vec())
                .express(true)
                .wait();
        })
        .wait()
        .map_err(|e| anyhow::anyhow!("zenoh: {e}"))?;

    // Each stream's thread reports its end here: the loop below waits on it (with the
    // timers' deadline), and a stream that fails ends the bridge, for its supervisor to restart.
    let (done_tx, done) = crossbeam_channel::unbounded::<(String, Result<()>)>();
    let mut threads = Vec::new();
    let spawn = |name: String, f: Box<dyn FnOnce() -> Result<()> + Send>| {
        let done_tx = done_tx.clone();
        std::thread::Builder::new()
            .name(name.clone())
            .spawn(move || {
                let r = f();
                let _ = done_tx.send((name, r));
            })
    };
    for s in plan.data_out.clone() {
        let c = ctx.clone();
        threads.push(spawn(
            format!("out {}", s.service),
            Box::new(move || streams::send_stream(c, s)),
        )?);
    }
    for s in plan.data_in.clone() {
        let c = ctx.clone();
        threads.push(spawn(
            format!("in {}", s.service),
            Box::new(move || streams::receive_stream(c, s)),
        )?);
    }
    let c = ctx.clone();
    let r = plan.reports_out.clone();
    threads.push(spawn(
        "out reports".into(),
        Box::new(move || streams::send_reports(c, r)),
    )?);
    for s in plan.reports_out.iter().filter(|s| s.report.every_message()) {
        let (c, s) = (ctx.clone(), s.clone());
        threads.push(spawn(
            format!("out {}", s.service),
            Box::new(move || streams::send_feed(c, s)),
        )?);
    }
    let c = ctx.clone();
    let r = plan.reports_in.clone();
    threads.push(spawn(
        "in reports".into(),
        Box::new(move || streams::receive_reports(c, r)),
    )?);
    // Swap requests typed on another host for this host's stages.
    let (swap_tx, swap_rx) = crossbeam_channel::bounded::<zenoh::query::Query>(4);
    let _swaps = session
        .declare_queryable(swap::key(&plan.pipeline, &plan.host))
        .callback(move |q| {
            if let Err(e) = swap_tx.try_send(q) {
                let _ = e
                    .into_inner()
                    .reply_err("busy: another swap request is queued")
                    .wait();
            }
        })
        .wait()
        .map_err(|e| anyhow::anyhow!("zenoh: {e}"))?;
    // Control requests (e-stop, reset, calibrate) for this host's stages from other hosts.
    let (ctl_tx, ctl_rx) =
        crossbeam_channel::bounded::<(x2c_shared::msg::Stage, zenoh::query::Query)>(16);
    let mut _controls = Vec::new();
    for st in cfg.stages_on(&plan.host) {
        let tx = ctl_tx.clone();
        _controls.push(
            session
                .declare_queryable(swap::control_key(&plan.pipeline, &plan.host, st))
                .callback(move |q| {
                    if let Err(e) = tx.try_send((st, q)) {
                        let _ = e
                            .into_inner()
                            .1
                            .reply_err("busy: too many queued requests")
                            .wait();
                    }
                })
                .wait()
                .map_err(|e| anyhow::anyhow!("zenoh: {e}"))?,
        );
    }
    let c = ctx.clone();
    threads.push(spawn(
        "control requests".into(),
        Box::new(move || {
            let bus = Bus::open_on(
                &c.plan.pipeline,
                Some(&c.plan.host),
                "x2c-bridge-control",
                c.mode,
                c.block_timeout,
            )?;
            swap::serve_control(&bus, ctl_rx, &|| c.stop.load(Ordering::Relaxed));
            Ok(())
        }),
    )?);
    let c = ctx.clone();
    threads.push(spawn(
        "swap requests".into(),
        Box::new(move || {
            let bus = Bus::open_on(
                &c.plan.pipeline,
                Some(&c.plan.host),
                "x2c-bridge-swap",
                c.mode,
                c.block_timeout,
            )?;
            swap::serve(&bus, swap_rx, &|| c.stop.load(Ordering::Relaxed));
            Ok(())
        }),
    )?);

    let bus = Bus::open_on(
        &plan.pipeline,
        Some(&plan.host),
        "x2c-bridge",
        cfg.pipeline.mode,
        ctx.block_timeout,
    )?;
    let tel_tx = bus.bridge_telemetry_sender(&plan.host)?;
    let mut tel = BridgeTelemetry::new(&plan.host);
    tel.streams = (plan.data_out.len() + plan.data_in.len()) as u32;
    let mut next_clock = Instant::now();
    let mut next_tel = Instant::now();
    let mut last_bytes = 0u64;
    let mut last_tel_at = Instant::now();
    let mut failed: Option<anyhow::Error> = None;
    tracing::info!(
        host = %plan.host,
        peers = ?plan.peers,
        out = plan.data_out.len(),
        inbound = plan.data_in.len(),
        "bridge up"
    );
    while !x2c_shared::runtime::stop_requested() {
        let now = Instant::now();
        if now >= next_clock {
            let synced = ask_clocks(&session, &plan, &clocks, view);
            next_clock = now
                + if synced {
                    CLOCK_PERIOD
                } else {
                    CLOCK_PERIOD_FAST
                };
        }
        if now >= next_tel {
            next_tel = now + TELEMETRY_PERIOD;
            fill(&mut tel, &session, &plan, &clocks, view, &stats);
            if ctx.awaiting_consumers.load(Ordering::Relaxed) > 0 {
                tel.state = StageState::Starting as u32;
            }
            let bytes = tel.bytes_sent + tel.bytes_received;
            let dt = last_tel_at.elapsed().as_secs_f64().max(1e-3);
            tel.bytes_per_s = (bytes - last_bytes) as f64 / dt;
            last_bytes = bytes;
            last_tel_at = Instant::now();
            tel.published_ns = x2c_shared::time::monotonic_ns();
            let _ = tel_tx.send(tel);
        }
        // Signals only set a flag, so the wait is bounded to see it within 50 ms.
        let left = next_clock
            .min(next_tel)
            .saturating_duration_since(Instant::now())
            .min(Duration::from_millis(50));
        match done.recv_timeout(left) {
            Ok((name, Err(e))) => {
                failed = Some(e.context(format!("stream {name}")));
                break;
            }
            Ok((name, Ok(()))) => tracing::debug!("stream {name} ended"),
            Err(_) => {}
        }
    }
    stop.store(true, Ordering::Relaxed);
    tel.state = StageState::Stopping as u32;
    let _ = tel_tx.send(tel);
    for t in threads {
        let _ = t.join();
    }
    let _ = session.close().wait();
    match failed {
        Some(e) => Err(e),
        None => Ok(()),
    }
}

/// Asks every peer's clock (the replies arrive on Zenoh's threads); true once every peer's
/// estimate is good enough to translate stamps.
fn ask_clocks(
    session: &zenoh::Session,
    plan: &Plan,
    clocks: &Arc<Clocks>,
    view: ClockView,
) -> bool {
    let mut all = true;
    for peer in &plan.peers {
        let t0 = view.now_ns();
        let c = clocks.clone();
        let p = peer.clone();
        let _ = session
            .get(plan.clock_key(peer))
            .callback(move |reply| {
                let t1 = view.now_ns();
                if let Ok(sample) = reply.result() {
                    let b = sample.payload().to_bytes();
                    if let Ok(arr) = <[u8; 8]>::try_from(&b[..]) {
                        c.add(&p, t0, u64::from_le_bytes(arr), t1);
                    }
                }
            })
            .congestion_control(CongestionControl::Drop)
            .priority(Priority::InteractiveHigh)
            .express(true)
            .timeout(Duration::from_millis(500))
            .wait();
        all &= clocks
            .estimate(peer, t0)
            .is_some_and(|e| e.uncertainty_ns <= SYNC_UNCERTAINTY_NS);
    }
    all
}

fn fill(
    tel: &mut BridgeTelemetry,
    session: &zenoh::Session,
    plan: &Plan,
    clocks: &Clocks,
    view: ClockView,
    stats: &Stats,
) {
    let load = |c: &std::sync::atomic::AtomicU64| c.load(Ordering::Relaxed);
    tel.peers = session.info().peers_zid().wait().count() as u32;
    tel.sent = load(&stats.sent);
    tel.received = load(&stats.received);
    tel.bytes_sent = load(&stats.bytes_sent);
    tel.bytes_received = load(&stats.bytes_received);
    tel.lost = load(&stats.lost);
    tel.dropped = load(&stats.dropped);
    tel.foreign = load(&stats.foreign);
    tel.unsynced = load(&stats.unsynced);
    // With several peers the worst one is reported.
    let mut worst: Option<clock::Estimate> = None;
    for p in &plan.peers {
        match clocks.estimate(p, view.now_ns()) {
            Some(e) if worst.is_none_or(|w| e.uncertainty_ns > w.uncertainty_ns) => worst = Some(e),
            Some(_) => {}
            None => {
                worst = None;
                break;
            }
        }
    }
    match worst {
        Some(e) => {
            tel.clock_offset_ns = e.offset_ns;
            tel.clock_uncertainty_ns = e.uncertainty_ns;
            tel.rtt_us = (e.rtt_ns / 1000) as u32;
            tel.state = if e.uncertainty_ns <= SYNC_UNCERTAINTY_NS
                && tel.peers as usize >= plan.peers.len()
            {
                StageState::Running as u32
            } else {
                StageState::Ready as u32
            };
        }
        None => {
            tel.clock_uncertainty_ns = u64::MAX;
            tel.state = StageState::Ready as u32;
        }
    }
}
