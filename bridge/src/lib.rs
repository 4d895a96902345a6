//! `x2c-bridge`: one per host of a multi-host set. It carries, over Eclipse Zenoh, every
//! service whose producer and consumer sit on different hosts; inside a host iceoryx2 stays
//! the transport. The supervisor of each host (`x2c up --host NAME`) starts and supervises it
//! like a stage.
//!
//! Files, by concern: `session` (the Zenoh config: endpoints, mutual TLS, sizes; refused
//! connections), `credentials` (the identities of a loopback set), `acl` (the access control
//! generated from the plan), `plan` (what crosses, from the config), `wire` (attachment and
//! credit layouts), `credit` (the lossless protocol, a pure state machine), `clock` (peer
//! clock offsets and steps), `streams` (what the data threads share), `send` and `receive`
//! (the data threads' two sides), `lane` (the frames lane's process and what it tells the
//! bridge), `reports` (telemetry, preview,
//! ticks, events), `requests` (e-stops, control requests and swaps across hosts, both ways).

pub mod acl;
pub mod clock;
pub mod credentials;
pub mod credit;
pub mod floor;
pub mod hops;
pub mod lane;
pub mod plan;
pub mod receive;
pub mod reports;
pub mod requests;
pub mod send;
pub mod session;
pub mod streams;
pub mod topology;
pub mod wire;

use std::path::PathBuf;
use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::{Duration, Instant};
use x2c_shared::time::TELEMETRY_PERIOD;

use anyhow::{Context, Result};
use x2c_shared::bus::RelayKind;
use x2c_shared::config::PipelineConfig;
use x2c_shared::exit::ConfigFault;
use x2c_shared::msg::{BridgeTelemetry, StageState};
use zenoh::qos::{CongestionControl, Priority};
use zenoh::query::ConsolidationMode;
use zenoh::Wait;

use crate::clock::{ClockView, Clocks, SYNC_UNCERTAINTY_NS};
use crate::plan::{Lane, Plan};
use crate::session::Refusals;
use crate::streams::{zerr, Ctx, Stats};

/// How often each peer's clock is asked (faster until the first good estimate). Its queries
/// and replies are about a fifth of an idle bridge's wake-ups, but a slower period (1 s was
/// tried) let a vector through a clock step a second late
/// (`hosts::trust::a_clock_step_mid_run_holds_stamped_data_until_the_estimate_is_new`).
const CLOCK_PERIOD: Duration = Duration::from_millis(200);
const CLOCK_PERIOD_FAST: Duration = Duration::from_millis(20);
/// How often each peer's clock is asked while no data stream crossed since the last query
/// (an idle set): the estimate's uncertainty grows by `clock::DRIFT_PPM` of its age, 2 ms
/// over 2 s, inside `SYNC_UNCERTAINTY_NS` with room for a 5 ms round trip, and the first
/// message after the pause brings the period back to `CLOCK_PERIOD` within a telemetry
/// period (a step is caught by the message's own stamp, `clock::Fit`, whatever the period).
/// Each query and its reply wake five threads on the two hosts; at 1 s the clock was about a
/// quarter of an idle set's wake-ups (issue 31).
const CLOCK_PERIOD_IDLE: Duration = Duration::from_secs(2);

/// The longest the bridge's telemetry goes unpublished: while none of its counts moved (no
/// data crossed, no peer came or went, nothing was lost, refused or resent) it is looked at
/// every telemetry period but published once a second, as the reports that carry it repeat an
/// unchanged one (`reports::REPEAT_UNCHANGED`). Each publication woke both bridges' report
/// threads and Zenoh's workers: 4 a second of an idle set's traffic (issue 31).
const TELEMETRY_PERIOD_IDLE: Duration = Duration::from_secs(1);

#[derive(Debug, clap::Parser)]
#[command(
    name = "x2c-bridge",
    version,
    about = "Carries the services that cross hosts over Zenoh"
)]
pub struct Args {
    /// The pipeline config (with a `[hosts]` table).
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
    /// Testing: step this bridge's view of its clock by this much ...
    #[arg(long, default_value_t = 0, allow_hyphen_values = true, hide = true)]
    pub clock_step_ns: i64,
    /// ... this long after the start (a suspend, a VM pause).
    #[arg(long, default_value_t = 0, hide = true)]
    pub clock_step_after_ms: u64,
    /// Print where the identity NAME (a host or a monitor of the set) is and exit: what a
    /// monitoring tool presents (a loopback set's logins are made now if missing).
    #[arg(long, value_name = "NAME")]
    pub identity: Option<String>,
    /// Benchmarks: Zenoh alone between this set's hosts `a` and `b` (`floor`), N control
    /// vectors and `--floor-frames` frames at `--floor-fps`; prints the samples and exits.
    #[arg(long, value_name = "N", hide = true)]
    pub floor: Option<usize>,
    #[arg(long, default_value_t = 0, hide = true)]
    pub floor_frames: usize,
    #[arg(long, default_value_t = 30.0, hide = true)]
    pub floor_fps: f64,
    /// Benchmarks: host `b`'s side of `--floor` (a process of its own), N control vectors.
    #[arg(long, value_name = "N", hide = true)]
    pub floor_peer: Option<usize>,
    /// The frames lane's process of a bridge (`lane`): started by the bridge itself.
    #[arg(long, hide = true)]
    pub frames_lane: bool,
    /// Testing: the step of `--clock-step-ns` at this CLOCK_MONOTONIC instant, not after a
    /// delay (a frames process steps with its bridge).
    #[arg(long, hide = true)]
    pub clock_step_at_ns: Option<u64>,
}

/// Runs the bridge until SIGTERM/SIGINT.
pub fn run(args: Args, refusals: Refusals) -> Result<()> {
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
    if let Some(name) = &args.identity {
        let id =
            session::identity_of(&cfg, name).map_err(|e| ConfigFault::new(format!("{e:#}")))?;
        let out = match id {
            session::Identity::Tls(t) => {
                serde_json::json!({"ca": t.ca, "cert": t.cert, "key": t.key})
            }
            // The password itself stays in its file: a tool reads it from there.
            session::Identity::Login(l) => {
                serde_json::json!({"user": l.user, "users_file": l.users_file})
            }
        };
        use std::io::Write;
        writeln!(std::io::stdout().lock(), "{out}")?;
        return Ok(());
    }
    if let Some(n) = args.floor {
        return floor::run(&args.config, &cfg, n, args.floor_frames, args.floor_fps);
    }
    if let Some(n) = args.floor_peer {
        return floor::peer(&cfg, n, args.floor_frames);
    }
    cfg.check_host(Some(&args.host))?;
    let lane = if args.frames_lane {
        Lane::Frames
    } else {
        Lane::Control
    };
    let whole = Plan::new(&cfg, &args.host);
    let streams = (whole.data_out.len() + whole.data_in.len()) as u32;
    let plan = whole.for_lane(lane);
    let zc = match lane {
        Lane::Control => session::zenoh_config(&cfg, &args.host),
        Lane::Frames => session::frames_config(&cfg, &args.host).and_then(|z| {
            z.with_context(|| format!("no frames cross to or from host {}", args.host))
        }),
    }
    .map_err(|e| ConfigFault::new(format!("{e:#}")))?;
    let view = ClockView {
        inject_ns: args.clock_offset_ns,
        step: (args.clock_step_ns != 0).then(|| {
            let at_ns = args.clock_step_at_ns.unwrap_or_else(|| {
                x2c_shared::time::monotonic_ns() + args.clock_step_after_ms * 1_000_000
            });
            (at_ns, args.clock_step_ns)
        }),
    };
    let clocks = Arc::new(Clocks::default());
    // Before Zenoh starts its workers, which inherit the frames lane's priority.
    let to_bridge = match lane {
        Lane::Frames => Some(lane::ToBridge::start(
            cfg.frames_priority_of(&args.host),
            clocks.clone(),
        )?),
        Lane::Control => None,
    };
    let session = zenoh::open(zc).wait().map_err(|e| {
        let what = match lane {
            Lane::Control => "the Zenoh session",
            Lane::Frames => "the frames' Zenoh session",
        };
        anyhow::anyhow!("opening {what} on {}: {e}", args.host)
    })?;
    let epoch = x2c_shared::time::monotonic_ns() ^ ((std::process::id() as u64) << 40) | 1;
    let ctx = Arc::new(Ctx {
        plan: plan.clone(),
        session: session.clone(),
        // Vectors only: the bridge's, never its frames process's (which would overwrite the
        // bridge's file at its stop).
        hops: match lane {
            Lane::Control => hops::HopLog::from_env(&args.host),
            Lane::Frames => None,
        },
        mode: cfg.pipeline.mode,
        block_timeout: Duration::from_millis(cfg.pipeline.block_timeout_ms),
        supervisor_pid: args.supervisor_pid,
        view,
        clocks,
        stats: Arc::new(Stats::default()),
        stop: streams::Stop::default(),
        epoch,
        awaiting_consumers: std::sync::atomic::AtomicUsize::new(
            plan.data_out
                .iter()
                .filter(|s| s.delivery == plan::Delivery::Credited)
                .count(),
        ),
    });
    // This run of the process, alive while its session to each peer is: receivers follow one
    // sending run at a time and ask for a resend when a peer's token comes back. Each lane's
    // process declares its own: a frames stream's receiver follows the token of the session
    // its frames come on.
    let _token = session
        .liveliness()
        .declare_token(plan.names().alive(&plan.host, epoch))
        .wait()
        .map_err(zerr)?;
    // This host's clock, for the other bridges' offset estimates (each lane's process keeps
    // its own, over its own session). Answered in the callback without waiting: one small
    // reply.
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
        .map_err(zerr)?;
    let (threads, out) = match to_bridge {
        Some(to) => (start_data_threads(&ctx)?, Out::Bridge(to)),
        None => {
            let incoming = Arc::new(requests::incoming(&ctx)?);
            // Started before this process's own threads, which it does not wait for.
            let frames = (!ctx.plan.frame_peers.is_empty())
                .then(|| lane::FramesLane::start(lane::Start { args: &args, view }))
                .transpose()?;
            let threads = start_threads(&ctx, &incoming)?;
            let bus = ctx.bus("telemetry")?;
            let tel_tx = bus.bridge_telemetry_sender(&plan.host)?;
            let publishing = Publishing {
                frames,
                tel_tx,
                streams,
                _bus: bus,
            };
            (threads, Out::Telemetry(Box::new(publishing)))
        }
    };
    let outcome = supervise(&ctx, &refusals, threads, out);
    if let Some(h) = &ctx.hops {
        h.write();
    }
    let _ = session.close().wait();
    outcome
}

type Done = crossbeam_channel::Receiver<(String, Result<()>)>;

/// Starts every stream's, report's and request's thread; each reports its end on the channel.
fn start_threads(
    ctx: &Arc<Ctx>,
    incoming: &Arc<requests::Incoming>,
) -> Result<(Vec<std::thread::JoinHandle<()>>, Done)> {
    let (mut threads, done_tx, done) = data_threads(ctx)?;
    let mut spawn = |name: String, f: Box<dyn FnOnce() -> Result<()> + Send>| -> Result<()> {
        threads.push(spawn_reporting(&done_tx, name, f)?);
        Ok(())
    };
    let plan = &ctx.plan;
    let (c, r) = (ctx.clone(), plan.reports_out.clone());
    spawn(
        "out reports".into(),
        Box::new(move || reports::send_reports(c, r)),
    )?;
    for s in plan.reports_out.iter().filter(|s| s.report.every_message()) {
        let (c, s) = (ctx.clone(), s.clone());
        spawn(
            format!("out {}", s.service),
            Box::new(move || reports::send_feed(c, s)),
        )?;
    }
    let (c, r) = (ctx.clone(), plan.reports_in.clone());
    spawn(
        "in reports".into(),
        Box::new(move || reports::receive_reports(c, r)),
    )?;
    for kind in [RelayKind::EStop, RelayKind::Control] {
        let c = ctx.clone();
        spawn(
            format!("relay {}", kind.as_str()),
            Box::new(move || requests::relay_control(&c, kind)),
        )?;
    }
    let c = ctx.clone();
    spawn(
        "relay swap".into(),
        Box::new(move || requests::relay_swap(&c)),
    )?;
    // Other hosts' requests: e-stops, the rest, swaps; each queue its own thread.
    for what in ["estop", "control"] {
        let (c, inc) = (ctx.clone(), incoming.clone());
        spawn(
            format!("incoming {what}"),
            Box::new(move || {
                let bus = c.bus(&format!("incoming-{what}"))?;
                let q = if what == "estop" {
                    &inc.estops
                } else {
                    &inc.controls
                };
                requests::serve_control(&bus, q, &c);
                Ok(())
            }),
        )?;
    }
    let (c, inc) = (ctx.clone(), incoming.clone());
    spawn(
        "incoming swaps".into(),
        Box::new(move || {
            let bus = c.bus("incoming-swap")?;
            requests::serve_swaps(&bus, &inc.swaps, &c);
            Ok(())
        }),
    )?;
    Ok((threads, done))
}

/// A thread that reports its end on `done`.
fn spawn_reporting(
    done: &crossbeam_channel::Sender<(String, Result<()>)>,
    name: String,
    f: Box<dyn FnOnce() -> Result<()> + Send>,
) -> Result<std::thread::JoinHandle<()>> {
    let done = done.clone();
    Ok(std::thread::Builder::new()
        .name(name.clone())
        .spawn(move || {
            let r = f();
            let _ = done.send((name, r));
        })?)
}

type Threads = (
    Vec<std::thread::JoinHandle<()>>,
    crossbeam_channel::Sender<(String, Result<()>)>,
    Done,
);

/// One thread per data stream of the plan and direction.
fn data_threads(ctx: &Arc<Ctx>) -> Result<Threads> {
    let (done_tx, done) = crossbeam_channel::unbounded::<(String, Result<()>)>();
    let mut threads = Vec::new();
    for s in ctx.plan.data_out.clone() {
        let (c, name) = (ctx.clone(), format!("out {}", s.service));
        let f = Box::new(move || send::send_stream(c, s));
        threads.push(spawn_reporting(&done_tx, name, f)?);
    }
    for s in ctx.plan.data_in.clone() {
        let (c, name) = (ctx.clone(), format!("in {}", s.service));
        let f = Box::new(move || receive::receive_stream(c, s));
        threads.push(spawn_reporting(&done_tx, name, f)?);
    }
    Ok((threads, done_tx, done))
}

/// The frames process's threads: its data streams only.
fn start_data_threads(ctx: &Arc<Ctx>) -> Result<(Vec<std::thread::JoinHandle<()>>, Done)> {
    let (threads, _, done) = data_threads(ctx)?;
    Ok((threads, done))
}

/// Where a process's counts go: the bridge publishes its telemetry (its frames process's
/// counts added); a frames process reports to its bridge.
enum Out {
    Telemetry(Box<Publishing>),
    Bridge(lane::ToBridge),
}

/// The bridge's telemetry port and its frames process, if frames cross.
struct Publishing {
    frames: Option<lane::FramesLane>,
    tel_tx: x2c_shared::bus::Sender<BridgeTelemetry>,
    /// Every data stream the bridge carries, both lanes'.
    streams: u32,
    _bus: x2c_shared::bus::Bus,
}

/// The process's own loop: clock queries, telemetry (or its report to the bridge), refused
/// connections, until a signal, a thread's failure or the frames process's end; then stops
/// every thread.
fn supervise(
    ctx: &Arc<Ctx>,
    refusals: &Refusals,
    (threads, done): (Vec<std::thread::JoinHandle<()>>, Done),
    mut out: Out,
) -> Result<()> {
    let plan = &ctx.plan;
    let mut tel = BridgeTelemetry::new(&plan.host);
    if let Out::Telemetry(p) = &out {
        tel.streams = p.streams;
    }
    let mut next_clock = Instant::now();
    let mut asked_at = Instant::now();
    let mut next_tel = Instant::now();
    let mut last_bytes = 0u64;
    let mut last_tel_at = Instant::now();
    let mut published_counts = None;
    let mut refused_seen = 0u32;
    let mut failed: Option<anyhow::Error> = None;
    let data_crossed =
        || ctx.stats.sent.load(Ordering::Relaxed) + ctx.stats.received.load(Ordering::Relaxed);
    let mut crossed_seen = data_crossed();
    let mut idle_clock = false;
    tracing::info!(
        host = %plan.host,
        peers = ?plan.peers,
        out = plan.data_out.len(),
        inbound = plan.data_in.len(),
        "bridge up"
    );
    while !x2c_shared::runtime::stop_requested() {
        let now = Instant::now();
        let crossed = data_crossed();
        if idle_clock && crossed != crossed_seen {
            // Data again: back to the working period at once.
            next_clock = next_clock.min(asked_at + CLOCK_PERIOD);
        }
        if now >= next_clock {
            let synced = ask_clocks(ctx);
            asked_at = now;
            idle_clock = synced && crossed == crossed_seen;
            crossed_seen = crossed;
            next_clock = now
                + if !synced {
                    CLOCK_PERIOD_FAST
                } else if idle_clock {
                    CLOCK_PERIOD_IDLE
                } else {
                    CLOCK_PERIOD
                };
        }
        let refused = refusals.count();
        if refused != refused_seen {
            tracing::warn!(
                refused_peers = refused,
                newly_refused = refused - refused_seen,
                last_reason = %refusals.last(),
                "refused connections at connect"
            );
            refused_seen = refused;
        }
        if now >= next_tel {
            next_tel = now + TELEMETRY_PERIOD;
            match &mut out {
                Out::Bridge(to) => {
                    if let Err(e) = to.report(lane_report(ctx, refused)) {
                        // Its bridge is gone (the pipe closed): so is the reason to run.
                        tracing::info!(error = %e, "the bridge does not read: the frames lane stops");
                        break;
                    }
                    // An idle frames lane looks once a second (the bridge's own telemetry
                    // goes out once a second then too); its stop wakes it (`lane::ToBridge`).
                    if to.quiet() {
                        next_tel = now + TELEMETRY_PERIOD_IDLE;
                    }
                }
                Out::Telemetry(p) => {
                    let Publishing { frames, tel_tx, .. } = &mut **p;
                    if let Some(end) = frames.as_mut().and_then(|f| f.ended()) {
                        failed = Some(anyhow::anyhow!("the frames lane's process ended: {end}"));
                        break;
                    }
                    let lane = frames.as_ref().map(|f| f.report());
                    fill(&mut tel, ctx, refused, lane);
                    let moved = counts(&tel);
                    if telemetry_due(last_tel_at.elapsed(), published_counts, moved) {
                        published_counts = Some(moved);
                        let bytes = tel.bytes_sent + tel.bytes_received;
                        let dt = last_tel_at.elapsed().as_secs_f64().max(1e-3);
                        tel.bytes_per_s = (bytes - last_bytes) as f64 / dt;
                        last_bytes = bytes;
                        last_tel_at = Instant::now();
                        tel.published_ns = x2c_shared::time::monotonic_ns();
                        let _ = tel_tx.send(tel);
                    } else {
                        // A reader that came since (`x2c status` waits 600 ms) gets the last
                        // one now.
                        tel_tx.offer_history();
                    }
                }
            }
        }
        // Until the next clock query or telemetry (signals only set a flag, seen then: within
        // the telemetry period, or a second for an idle frames lane, which its bridge's stop
        // wakes at once); a receiver that needs a fresh clock sample cuts it short.
        let left = next_clock
            .min(next_tel)
            .saturating_duration_since(Instant::now())
            .min(TELEMETRY_PERIOD_IDLE);
        if ctx.clocks.sleep_unless_wanted(left) {
            // A receiver doubts the estimate: ask now, but not more often than the fast period.
            next_clock = next_clock.min(asked_at + CLOCK_PERIOD_FAST);
        }
        match done.try_recv() {
            Ok((name, Err(e))) => {
                failed = Some(e.context(format!("stream {name}")));
                break;
            }
            Ok((name, Ok(()))) => tracing::debug!(thread = %name, "thread ended"),
            Err(_) => {}
        }
    }
    ctx.stop.set();
    if let Out::Telemetry(p) = &mut out {
        tel.state = StageState::Stopping as u32;
        let _ = p.tel_tx.send(tel);
        if let Some(f) = &mut p.frames {
            f.stop();
        }
    }
    for t in threads {
        let _ = t.join();
    }
    match failed {
        Some(e) => Err(e),
        None => Ok(()),
    }
}

/// Asks every peer's clock (the replies arrive on Zenoh's threads); true once every peer's
/// estimate is good enough to translate stamps. No consolidation: each reply is one sample,
/// and the ACL lets only that peer answer on its clock key.
fn ask_clocks(ctx: &Arc<Ctx>) -> bool {
    let mut all = true;
    for peer in &ctx.plan.peers {
        let view = ctx.view;
        let t0 = view.now_ns();
        let c = ctx.clocks.clone();
        let p = peer.clone();
        let _ = ctx
            .session
            .get(ctx.plan.clock_key(peer))
            .consolidation(ConsolidationMode::None)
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
        all &= ctx
            .clocks
            .estimate(peer, t0)
            .is_some_and(|e| e.uncertainty_ns <= SYNC_UNCERTAINTY_NS);
    }
    all
}

/// Whether the telemetry just filled is published (see [`TELEMETRY_PERIOD_IDLE`]): its counts
/// moved since the last one published, or that one is about a second old (looked at every
/// `TELEMETRY_PERIOD`, so "about": within half a period).
fn telemetry_due(since_published: Duration, published: Option<Counts>, now: Counts) -> bool {
    published != Some(now) || since_published + TELEMETRY_PERIOD / 2 >= TELEMETRY_PERIOD_IDLE
}

type Counts = [u64; 15];

/// What makes the bridge's telemetry worth publishing before [`TELEMETRY_PERIOD_IDLE`]: its
/// counts. Not the bytes: the reports count theirs too, so each bridge's telemetry crossing
/// would move the other's (a ping-pong at the telemetry period); data crossing moves `sent` or
/// `received`. Nor the clock's estimate, which ages by itself.
fn counts(t: &BridgeTelemetry) -> Counts {
    [
        t.state as u64,
        t.peers as u64,
        t.sent,
        t.received,
        t.lost,
        t.dropped,
        t.foreign,
        t.unsynced,
        t.undelivered,
        t.duplicates,
        t.resent,
        t.refused_epochs,
        t.overwritten,
        t.refused_peers as u64,
        t.clock_steps as u64,
    ]
}

/// What a frames process reports to its bridge ([`lane::LaneReport`]).
fn lane_report(ctx: &Ctx, refused: u32) -> lane::LaneReport {
    lane::LaneReport {
        peers: ctx.session.info().peers_zid().wait().count() as u32,
        awaiting: ctx.awaiting_consumers.load(Ordering::Relaxed) as u32,
        refused,
        stats: ctx.stats.snapshot(),
    }
}

/// The bridge's telemetry: its own counts and, where frames cross, its frames process's
/// (`lane`: `None` without one, `Some(None)` until its first report).
fn fill(
    tel: &mut BridgeTelemetry,
    ctx: &Ctx,
    refused: u32,
    lane: Option<Option<lane::LaneReport>>,
) {
    let load = |c: &std::sync::atomic::AtomicU64| c.load(Ordering::Relaxed);
    let frames = lane.flatten().unwrap_or_default();
    let stats = &ctx.stats.summed_with(&frames.stats);
    // A host counts once every lane it shares with this one is up: a frame peer whose frames
    // session is down is not counted (the zids of a TLS set's two lanes differ, so this counts
    // the missing frames sessions rather than matching peers).
    let frames_missing = ctx
        .plan
        .frame_peers
        .len()
        .saturating_sub(frames.peers as usize);
    tel.peers =
        (ctx.session.info().peers_zid().wait().count()).saturating_sub(frames_missing) as u32;
    tel.sent = load(&stats.sent);
    tel.received = load(&stats.received);
    tel.bytes_sent = load(&stats.bytes_sent);
    tel.bytes_received = load(&stats.bytes_received);
    tel.lost = load(&stats.lost);
    tel.dropped = load(&stats.dropped);
    tel.foreign = load(&stats.foreign);
    tel.unsynced = load(&stats.unsynced);
    tel.undelivered = load(&stats.undelivered);
    tel.duplicates = load(&stats.duplicates);
    tel.resent = load(&stats.resent);
    tel.refused_epochs = load(&stats.refused_epochs);
    tel.overwritten = load(&stats.overwritten);
    tel.refused_peers = refused + frames.refused;
    tel.clock_steps = ctx.clocks.steps.load(Ordering::Relaxed);
    // With several peers the worst one is reported.
    let mut worst: Option<clock::Estimate> = None;
    for p in &ctx.plan.peers {
        match ctx.clocks.estimate(p, ctx.view.now_ns()) {
            Some(e) if worst.is_none_or(|w| e.uncertainty_ns > w.uncertainty_ns) => worst = Some(e),
            Some(_) => {}
            None => {
                worst = None;
                break;
            }
        }
    }
    tel.state = match worst {
        Some(e) => {
            tel.clock_offset_ns = e.offset_ns;
            tel.clock_uncertainty_ns = e.uncertainty_ns;
            tel.rtt_us = (e.rtt_ns / 1000) as u32;
            if e.uncertainty_ns <= SYNC_UNCERTAINTY_NS && tel.peers as usize >= ctx.plan.peers.len()
            {
                StageState::Running as u32
            } else {
                StageState::Ready as u32
            }
        }
        None => {
            tel.clock_uncertainty_ns = u64::MAX;
            StageState::Ready as u32
        }
    };
    let lane_starting = match lane {
        Some(Some(r)) => r.awaiting > 0,
        Some(None) => true,
        None => false,
    };
    if ctx.awaiting_consumers.load(Ordering::Relaxed) > 0 || lane_starting {
        tel.state = StageState::Starting as u32;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn idle_telemetry_goes_once_a_second_and_at_once_when_a_count_moves() {
        let mut tel = BridgeTelemetry::new("robot");
        let quiet = counts(&tel);
        let ms = Duration::from_millis;
        // Nothing moved: not at the next looks, then once about a second went by.
        assert!(!telemetry_due(ms(250), Some(quiet), quiet));
        assert!(!telemetry_due(ms(750), Some(quiet), quiet));
        assert!(telemetry_due(ms(1000), Some(quiet), quiet));
        // The bytes and the clock move by themselves (the reports count theirs): no reason.
        tel.bytes_received += 4096;
        tel.clock_uncertainty_ns = 1_000;
        assert!(!telemetry_due(ms(250), Some(quiet), counts(&tel)));
        // Data crossed, a peer went, a connection was refused: at once.
        for moved in [
            |t: &mut BridgeTelemetry| t.received += 1,
            |t: &mut BridgeTelemetry| t.peers += 1,
            |t: &mut BridgeTelemetry| t.refused_peers += 1,
            |t: &mut BridgeTelemetry| t.lost += 1,
        ] {
            let mut t = tel;
            moved(&mut t);
            assert!(telemetry_due(ms(250), Some(quiet), counts(&t)));
        }
        // The first is always published.
        assert!(telemetry_due(ms(0), None, quiet));
    }
}
