//! The threads that move messages between a host's iceoryx2 bus and Zenoh. One thread per
//! data stream and direction, each with its own iceoryx2 node (ports are not thread-safe), so
//! a stream that waits (back-pressure, a full credit window) holds up no other stream, and
//! control vectors never queue behind frames. Zenoh callbacks only hand over to a channel
//! (`try_send`): none of them ever blocks.
//!
//! Copies: the frame path inside a host is zero-copy; across hosts each message is copied
//! twice, on purpose and unavoidably: out of shared memory into the Zenoh buffer that goes to
//! the socket, and on the other host from the received buffer into a loaned shared-memory
//! sample.

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use crossbeam_channel::{bounded, RecvTimeoutError};
use x2c_shared::admit::Admission;
use x2c_shared::bus::{Bus, FrameReceiver, FrameSender, Receiver, Sender};
use x2c_shared::config::DeliveryMode;
use x2c_shared::msg::{
    as_bytes, from_bytes, ActuatorTelemetry, BridgeTelemetry, ControlMsg, EventMsg, FrameHeader,
    GroundTruthMsg, PreviewMsg, Stamped, Telemetry, TickMsg,
};
use zenoh::qos::{CongestionControl, Priority};
use zenoh::Wait;

use crate::clock::{ClockView, Clocks};
use crate::plan::{DataStream, Delivery, Payload, Plan, Report, ReportStream};
use crate::wire::{Credit, Meta};

/// Messages in flight per credited stream: the sender stops at this many unacknowledged, so
/// the producer on its host feels the remote consumer's back-pressure.
pub const WINDOW: u64 = 4;
/// How often a receiving bridge repeats its grant while nothing arrives.
const HEARTBEAT: Duration = Duration::from_millis(100);
/// How often idle loops look at the stop flag.
const IDLE: Duration = Duration::from_millis(20);

/// Counters of one bridge, shared by its threads (they go into [`BridgeTelemetry`]).
#[derive(Default)]
pub struct Stats {
    pub sent: AtomicU64,
    pub received: AtomicU64,
    pub bytes_sent: AtomicU64,
    pub bytes_received: AtomicU64,
    pub lost: AtomicU64,
    pub dropped: AtomicU64,
    pub foreign: AtomicU64,
    pub unsynced: AtomicU64,
}

/// The message types a bridge reads and writes on iceoryx2.
pub trait Msg:
    iceoryx2::prelude::ZeroCopySend + std::fmt::Debug + Copy + Stamped + 'static
{
}
impl<T: iceoryx2::prelude::ZeroCopySend + std::fmt::Debug + Copy + Stamped + 'static> Msg for T {}

fn add(c: &AtomicU64, n: u64) {
    c.fetch_add(n, Ordering::Relaxed);
}

/// What every thread of one bridge shares.
pub struct Ctx {
    pub plan: Plan,
    pub session: zenoh::Session,
    pub mode: DeliveryMode,
    pub block_timeout: Duration,
    pub supervisor_pid: Option<u32>,
    pub view: ClockView,
    pub clocks: Arc<Clocks>,
    pub stats: Arc<Stats>,
    pub stop: Arc<AtomicBool>,
    /// This run's epoch (see [`Meta::epoch`]).
    pub epoch: u64,
    /// Credited streams this bridge sends whose remote consumer is not there yet: until it is
    /// 0 the bridge reports `starting`, so its supervisor starts no local stage before the
    /// other host can take what they produce (their first frames would otherwise wait, and
    /// reach the actuator too old to follow).
    pub awaiting_consumers: std::sync::atomic::AtomicUsize,
}

impl Ctx {
    fn bus(&self, what: &str) -> Result<Bus> {
        Bus::open_on(
            &self.plan.pipeline,
            Some(&self.plan.host),
            &format!("x2c-bridge-{what}"),
            self.mode,
            self.block_timeout,
        )
        .with_context(|| format!("opening the bus for {what}"))
    }
    fn stopped(&self) -> bool {
        self.stop.load(Ordering::Relaxed)
    }
}

fn zerr(e: zenoh::Error) -> anyhow::Error {
    anyhow::anyhow!("zenoh: {e}")
}

fn priority_of(p: Payload) -> Priority {
    match p {
        Payload::Controls => Priority::RealTime,
        Payload::Truth => Priority::Data,
        Payload::Frames { .. } => Priority::DataLow,
    }
}

fn topic(service: &str) -> &str {
    service.rsplit('/').next().unwrap_or(service)
}

// ---------------------------------------------------------------------------------------
// Sending side

/// The sending side's view of the receiver's grants.
#[derive(Default)]
struct Grants {
    credit: Mutex<Option<(Credit, Instant)>>,
    /// Seq up to which in-flight messages were given up as lost (see [`send_stream`]).
    forgiven: AtomicU64,
}

impl Grants {
    fn ready(&self) -> bool {
        self.credit
            .lock()
            .ok()
            .and_then(|c| *c)
            .is_some_and(|(c, at)| c.ready == 1 && at.elapsed() < 10 * HEARTBEAT)
    }
    /// Newest seq of `epoch` the receiver has, and how long ago it last spoke.
    fn acked(&self, epoch: u64) -> (u64, Option<Duration>) {
        let (acked, age) = match self.credit.lock().ok().and_then(|c| *c) {
            Some((c, at)) => (
                if c.epoch == epoch { c.acked } else { 0 },
                Some(at.elapsed()),
            ),
            None => (0, None),
        };
        (acked.max(self.forgiven.load(Ordering::Relaxed)), age)
    }
}

/// A local producer's messages, read for sending.
enum Source {
    Frames(FrameReceiver),
    Controls(Receiver<ControlMsg>, Admission),
    Truth(Receiver<GroundTruthMsg>),
}

impl Source {
    fn open(ctx: &Ctx, bus: &Bus, s: &DataStream) -> Result<Source> {
        Ok(match s.payload {
            Payload::Frames { .. } => Source::Frames(bus.frame_receiver(&s.service)?),
            Payload::Controls => Source::Controls(
                bus.receiver(&s.service)?,
                Admission::new(ctx.supervisor_pid, "x2c-regress"),
            ),
            Payload::Truth => Source::Truth(bus.advisory_receiver(&s.service)?),
        })
    }

    fn wait(&self, d: Duration) {
        match self {
            Source::Frames(rx) => rx.wait(d),
            Source::Controls(rx, _) => rx.wait(d),
            Source::Truth(rx) => rx.wait(d),
        }
    }

    /// The next message's bytes, stamps moved into the bridge's view (`+inject`). With
    /// `newest`, everything older than the newest queued message is skipped and counted.
    fn take(&mut self, newest: bool, inject_ns: i64, stats: &Stats) -> Result<Option<Vec<u8>>> {
        let mut out = None;
        loop {
            let next = match self {
                Source::Frames(rx) => rx.try_recv()?.map(|sample| {
                    let mut h = *sample.user_header();
                    h.shift_stamps(inject_ns);
                    let mut b = Vec::with_capacity(
                        std::mem::size_of::<FrameHeader>() + sample.payload().len(),
                    );
                    b.extend_from_slice(as_bytes(&h));
                    // The copy out of shared memory into the buffer Zenoh sends.
                    b.extend_from_slice(sample.payload());
                    b
                }),
                Source::Controls(rx, admission) => match rx.try_recv_from()? {
                    Some((mut m, origin)) => {
                        if !admission.admits(&origin) {
                            add(&stats.foreign, 1);
                            continue;
                        }
                        m.shift_stamps(inject_ns);
                        Some(as_bytes(&m).to_vec())
                    }
                    None => None,
                },
                Source::Truth(rx) => rx.try_recv()?.map(|m| as_bytes(&m).to_vec()),
            };
            match next {
                Some(b) => {
                    if out.replace(b).is_some() {
                        add(&stats.dropped, 1);
                    }
                    if !newest {
                        return Ok(out);
                    }
                }
                None => return Ok(out),
            }
        }
    }
}

/// Sends one local service to the host that consumes it.
///
/// Credited (lossless): the local consumer port is made only once the receiving bridge says
/// its own consumer exists, so the producer's connect handshake completes only when the
/// remote consumer does. Then at most [`WINDOW`] messages are unacknowledged; while the window
/// is full nothing is taken from the local queue, so the producer is back-pressured (bounded
/// by its `block_timeout_ms`). Messages lost in transit (a Zenoh session re-established) are
/// never acknowledged: when the receiver keeps granting but stops advancing for
/// `block_timeout_ms`, they are given up, and the receiver counts the gap as lost.
pub fn send_stream(ctx: Arc<Ctx>, s: DataStream) -> Result<()> {
    let name = format!("out-{}", topic(&s.service));
    let bus = ctx.bus(&name)?;
    let credited = s.delivery == Delivery::Credited;
    let publisher = ctx
        .session
        .declare_publisher(s.service.clone())
        .priority(priority_of(s.payload))
        .congestion_control(if credited {
            CongestionControl::Block
        } else {
            CongestionControl::Drop
        })
        .express(s.payload == Payload::Controls)
        .wait()
        .map_err(zerr)?;
    let grants = Arc::new(Grants::default());
    let (bell_tx, bell) = bounded::<()>(1);
    let g = grants.clone();
    let _credits = ctx
        .session
        .declare_subscriber(ctx.plan.credit_key(&s))
        .callback(move |sample| {
            if let Some(c) = Credit::decode(&sample.payload().to_bytes()) {
                if let Ok(mut slot) = g.credit.lock() {
                    *slot = Some((c, Instant::now()));
                }
                let _ = bell_tx.try_send(());
            }
        })
        .wait()
        .map_err(zerr)?;
    if credited {
        tracing::info!(stream = %s.service, to = %s.to, "waiting for the consumer on host {}", s.to);
        while !grants.ready() {
            if ctx.stopped() {
                return Ok(());
            }
            let _ = bell.recv_timeout(HEARTBEAT);
        }
        tracing::info!(stream = %s.service, "consumer on host {} ready", s.to);
        ctx.awaiting_consumers.fetch_sub(1, Ordering::Relaxed);
    }
    let mut source = Source::open(&ctx, &bus, &s)?;
    let mut seq = 0u64;
    let mut stuck_since: Option<(Instant, u64)> = None;
    while !ctx.stopped() {
        if credited {
            let (acked, heard) = grants.acked(ctx.epoch);
            if seq.saturating_sub(acked) >= WINDOW {
                let now = Instant::now();
                let since = match stuck_since {
                    Some((t, a)) if a == acked => t,
                    _ => {
                        stuck_since = Some((now, acked));
                        now
                    }
                };
                if heard.is_some_and(|h| h < 3 * HEARTBEAT) && now - since > ctx.block_timeout {
                    tracing::warn!(
                        stream = %s.service,
                        "{} messages sent to {} were never acknowledged; counting them lost",
                        seq - acked,
                        s.to
                    );
                    grants.forgiven.store(seq, Ordering::Relaxed);
                    stuck_since = None;
                }
                let _ = bell.recv_timeout(IDLE);
                continue;
            }
            stuck_since = None;
        }
        match source.take(
            s.delivery == Delivery::Newest,
            ctx.view.inject_ns,
            &ctx.stats,
        )? {
            Some(bytes) => {
                seq += 1;
                let meta = Meta {
                    epoch: ctx.epoch,
                    seq,
                    sent_ns: ctx.view.now_ns(),
                };
                let n = bytes.len() as u64;
                publisher
                    .put(bytes)
                    .attachment(meta.encode())
                    .wait()
                    .map_err(zerr)?;
                add(&ctx.stats.sent, 1);
                add(&ctx.stats.bytes_sent, n);
            }
            None => source.wait(IDLE),
        }
    }
    Ok(())
}

// ---------------------------------------------------------------------------------------
// Receiving side

/// Publishes what arrived to the local consumer.
#[allow(clippy::large_enum_variant)] // one per stream thread, made once
enum Sink {
    Frames(FrameSender),
    Controls(Sender<ControlMsg>),
    Truth(Sender<GroundTruthMsg>),
}

impl Sink {
    fn open(bus: &Bus, s: &DataStream) -> Result<Sink> {
        Ok(match s.payload {
            Payload::Frames { max_bytes } => Sink::Frames(bus.frame_sender(&s.service, max_bytes)?),
            Payload::Controls => Sink::Controls(bus.sender(&s.service)?),
            Payload::Truth => Sink::Truth(bus.advisory_sender(&s.service)?),
        })
    }

    /// Whether the local consumer is connected (waits up to `d` for it).
    fn connected(&self, d: Duration) -> bool {
        match self {
            Sink::Frames(tx) => tx.wait_for_consumers(1, d).is_ok(),
            Sink::Controls(tx) => tx.wait_for_consumers(1, d).is_ok(),
            Sink::Truth(tx) => tx.wait_for_consumers(1, d).is_ok(),
        }
    }

    /// Delivers one message, its stamps shifted by `delta_ns`; false if it was malformed.
    fn deliver(&self, b: &[u8], delta_ns: i64) -> Result<bool> {
        match self {
            Sink::Frames(tx) => {
                let hl = std::mem::size_of::<FrameHeader>();
                let Some(mut h) = b.get(..hl).and_then(from_bytes::<FrameHeader>) else {
                    return Ok(false);
                };
                let pixels = &b[hl..];
                if h.payload_len() != pixels.len() {
                    return Ok(false);
                }
                h.shift_stamps(delta_ns);
                // The copy from the received buffer into the loaned shared-memory sample.
                tx.send_with(pixels.len(), |hdr, out| {
                    *hdr = h;
                    out.copy_from_slice(pixels);
                })?;
            }
            Sink::Controls(tx) => {
                let Some(mut m) = from_bytes::<ControlMsg>(b) else {
                    return Ok(false);
                };
                m.shift_stamps(delta_ns);
                tx.send(m)?;
            }
            Sink::Truth(tx) => {
                let Some(m) = from_bytes::<GroundTruthMsg>(b) else {
                    return Ok(false);
                };
                tx.send(m)?;
            }
        }
        Ok(true)
    }
}

/// Receives one service from the host that produces it and publishes it to the local
/// consumer (see [`send_stream`] for the credit protocol).
pub fn receive_stream(ctx: Arc<Ctx>, s: DataStream) -> Result<()> {
    let name = format!("in-{}", topic(&s.service));
    let bus = ctx.bus(&name)?;
    let sink = Sink::open(&bus, &s)?;
    let capacity = match s.delivery {
        Delivery::Credited => (2 * WINDOW) as usize,
        Delivery::Newest => 2,
        Delivery::Fifo => 256,
    };
    let (tx, rx) = bounded::<(Meta, Vec<u8>)>(capacity);
    let stats = ctx.stats.clone();
    let _sub = ctx
        .session
        .declare_subscriber(s.service.clone())
        .callback(move |sample| {
            let Some(meta) = sample
                .attachment()
                .and_then(|a| Meta::decode(&a.to_bytes()))
            else {
                return;
            };
            let bytes = sample.payload().to_bytes().into_owned();
            add(&stats.bytes_received, bytes.len() as u64);
            if tx.try_send((meta, bytes)).is_err() {
                // Never blocks: a full queue (realtime, advisory) drops and counts.
                add(&stats.dropped, 1);
            }
        })
        .wait()
        .map_err(zerr)?;
    let credit_pub = ctx
        .session
        .declare_publisher(ctx.plan.credit_key(&s))
        .priority(Priority::RealTime)
        .express(true)
        .wait()
        .map_err(zerr)?;
    let mut grant = Credit {
        epoch: 0,
        acked: 0,
        ready: 0,
    };
    let send_grant = |g: &Credit| {
        let _ = credit_pub.put(g.encode()).wait();
    };
    while !sink.connected(HEARTBEAT) {
        if ctx.stopped() {
            return Ok(());
        }
        send_grant(&grant);
    }
    grant.ready = 1;
    send_grant(&grant);
    tracing::info!(stream = %s.service, from = %s.from, "local consumer connected");
    let mut expected = 1u64;
    let mut last_grant = Instant::now();
    while !ctx.stopped() {
        if last_grant.elapsed() >= HEARTBEAT {
            send_grant(&grant);
            last_grant = Instant::now();
        }
        let (meta, bytes) = match rx.recv_timeout(HEARTBEAT) {
            Ok(m) => m,
            Err(RecvTimeoutError::Timeout) => continue,
            Err(RecvTimeoutError::Disconnected) => break,
        };
        if meta.epoch != grant.epoch {
            grant.epoch = meta.epoch;
            expected = 1;
        }
        if meta.seq < expected {
            continue; // already delivered (a duplicate)
        }
        if meta.seq > expected {
            add(&ctx.stats.lost, meta.seq - expected);
            tracing::warn!(stream = %s.service, "{} messages from {} lost in transit", meta.seq - expected, s.from);
        }
        expected = meta.seq + 1;
        let delta = loop {
            if let Some(d) = ctx.clocks.wait_delta_for(&s.from, &ctx.view, HEARTBEAT) {
                break Some(d);
            }
            add(&ctx.stats.unsynced, 1);
            if s.delivery != Delivery::Credited || ctx.stopped() {
                break None;
            }
            send_grant(&grant); // still here, still waiting for the clock
        };
        if let Some(d) = delta {
            if !sink.deliver(&bytes, d)? {
                tracing::warn!(stream = %s.service, "a malformed message from {} was dropped", s.from);
                add(&ctx.stats.dropped, 1);
            }
            add(&ctx.stats.received, 1);
        }
        grant.acked = meta.seq;
        send_grant(&grant);
        last_grant = Instant::now();
    }
    Ok(())
}

// ---------------------------------------------------------------------------------------
// Reports (telemetry, preview, ticks, events): from the host that writes them to every other

/// A latest-only report unchanged for this long is sent again anyway, for a late subscriber
/// (and the event log's recent events, likewise).
const REPEAT_UNCHANGED: Duration = Duration::from_secs(1);
/// Events a host that joins late still gets (the event log's history on iceoryx2).
const EVENT_HISTORY: usize = 16;

fn latest_bytes<T: Stamped + Msg>(rx: &Receiver<T>, inject_ns: i64) -> Option<Vec<u8>> {
    let mut m = rx.latest().ok().flatten()?;
    m.shift_stamps(inject_ns);
    Some(as_bytes(&m).to_vec())
}

fn report_publisher(
    ctx: &Ctx,
    s: &ReportStream,
    cc: CongestionControl,
) -> Result<zenoh::pubsub::Publisher<'static>> {
    ctx.session
        .declare_publisher(s.service.clone())
        .priority(Priority::Data)
        .congestion_control(cc)
        .wait()
        .map_err(zerr)
}

fn put_report(ctx: &Ctx, p: &zenoh::pubsub::Publisher<'static>, b: Vec<u8>) {
    let n = b.len() as u64;
    let meta = Meta {
        epoch: ctx.epoch,
        seq: 0,
        sent_ns: ctx.view.now_ns(),
    };
    if p.put(b).attachment(meta.encode()).wait().is_ok() {
        add(&ctx.stats.bytes_sent, n);
    }
}

/// Sends this host's latest-only reports (its stages' telemetry, the actuator's, its
/// bridge's, the preview) to the other hosts ten times a second, each only when it changed
/// (or a second went by): newest only, never waited for.
pub fn send_reports(ctx: Arc<Ctx>, streams: Vec<ReportStream>) -> Result<()> {
    let bus = ctx.bus("out-reports")?;
    type Read = Box<dyn Fn() -> Option<Vec<u8>>>;
    struct Out {
        publisher: zenoh::pubsub::Publisher<'static>,
        read: Read,
        last: Vec<u8>,
        last_sent: Option<Instant>,
    }
    let mut outs: Vec<Out> = Vec::new();
    for s in streams.iter().filter(|s| !s.report.every_message()) {
        let inject = ctx.view.inject_ns;
        let read: Read = match s.report {
            Report::Stage(st) => {
                let rx = bus.telemetry_receiver(st)?;
                Box::new(move || latest_bytes::<Telemetry>(&rx, inject))
            }
            Report::Actuator => {
                let rx = bus.actuator_telemetry_receiver()?;
                Box::new(move || latest_bytes::<ActuatorTelemetry>(&rx, inject))
            }
            Report::Bridge => {
                let rx = bus.bridge_telemetry_receiver(&s.from)?;
                Box::new(move || latest_bytes::<BridgeTelemetry>(&rx, inject))
            }
            Report::Preview => {
                let rx = bus.preview_receiver()?;
                Box::new(move || latest_bytes::<PreviewMsg>(&rx, inject))
            }
            Report::Ticks | Report::Events => unreachable!("filtered above"),
        };
        outs.push(Out {
            publisher: report_publisher(&ctx, s, CongestionControl::Drop)?,
            read,
            last: Vec::new(),
            last_sent: None,
        });
    }
    let tick = crossbeam_channel::tick(Duration::from_millis(100));
    while !ctx.stopped() {
        let _ = tick.recv_timeout(HEARTBEAT);
        for o in &mut outs {
            let due = o.last_sent.is_none_or(|t| t.elapsed() >= REPEAT_UNCHANGED);
            // `None`: nothing new since the last read (the producer is quiet or gone); the
            // newest is still what a late reader should see.
            let fresh = (o.read)().filter(|b| *b != o.last);
            let repeat = due && !o.last.is_empty();
            if fresh.is_none() && !repeat {
                continue;
            }
            if let Some(b) = fresh {
                o.last = b;
            }
            put_report(&ctx, &o.publisher, o.last.clone());
            o.last_sent = Some(Instant::now());
        }
    }
    Ok(())
}

/// Sends every message of one of this host's in-order reports (the ticks, the supervisor's
/// events) as it is written, woken by its iceoryx2 event. Reliable and blocking under
/// congestion: its own thread, so it holds up nothing else.
pub fn send_feed(ctx: Arc<Ctx>, s: ReportStream) -> Result<()> {
    let bus = ctx.bus(&format!("out-{}", topic(&s.service)))?;
    let publisher = report_publisher(&ctx, &s, CongestionControl::Block)?;
    let inject = ctx.view.inject_ns;
    /// Sends everything `rx` holds; `keep` sees each message's bytes first.
    fn drain<T: Msg>(
        ctx: &Ctx,
        p: &zenoh::pubsub::Publisher<'static>,
        rx: &Receiver<T>,
        inject: i64,
        mut keep: impl FnMut(&[u8]),
    ) {
        while let Ok(Some(mut m)) = rx.try_recv() {
            m.shift_stamps(inject);
            let b = as_bytes(&m).to_vec();
            keep(&b);
            put_report(ctx, p, b);
        }
    }
    match s.report {
        Report::Ticks => {
            let rx = bus.tick_receiver()?;
            while !ctx.stopped() {
                drain::<TickMsg>(&ctx, &publisher, &rx, inject, |_| {});
                rx.wait(HEARTBEAT);
            }
        }
        Report::Events => {
            // Zenoh keeps no history: a host that joins (or rejoins) later would miss what
            // happened before. The log's last 16 events go again every second; receivers
            // deliver each event once (by its stamp).
            let rx = bus.event_receiver()?;
            let mut recent: std::collections::VecDeque<Vec<u8>> = Default::default();
            let mut repeated = Instant::now();
            while !ctx.stopped() {
                drain::<EventMsg>(&ctx, &publisher, &rx, inject, |b| {
                    if recent.len() == EVENT_HISTORY {
                        recent.pop_front();
                    }
                    recent.push_back(b.to_vec());
                });
                if repeated.elapsed() >= REPEAT_UNCHANGED {
                    recent
                        .iter()
                        .for_each(|b| put_report(&ctx, &publisher, b.clone()));
                    repeated = Instant::now();
                }
                rx.wait(HEARTBEAT);
            }
        }
        other => anyhow::bail!("{other:?} is a latest-only report, not a feed"),
    }
    Ok(())
}

/// Publishes the other hosts' reports on this host's bus, stamps in this host's clock, so
/// `x2c status` and `x2c monitor` on any host see every stage, every bridge, the twin and
/// every host's events.
pub fn receive_reports(ctx: Arc<Ctx>, streams: Vec<ReportStream>) -> Result<()> {
    let bus = ctx.bus("in-reports")?;
    type Publish = Box<dyn FnMut(&[u8], i64) -> bool>;
    let (tx, rx) = bounded::<(usize, Vec<u8>)>(256);
    let mut publish: Vec<(String, Publish)> = Vec::new();
    let mut subs = Vec::new();
    // What arrives here may come rarely (events, a finished run's last preview): hand each
    // service's history to its late readers (the monitor) now and then.
    let mut offers: Vec<Box<dyn Fn()>> = Vec::new();
    let mut offered = Instant::now();
    fn with_offer<T: Msg>(
        out: Sender<T>,
        offers: &mut Vec<Box<dyn Fn()>>,
    ) -> std::rc::Rc<Sender<T>> {
        let out = std::rc::Rc::new(out);
        let o = out.clone();
        offers.push(Box::new(move || o.offer_history()));
        out
    }
    for (i, s) in streams.into_iter().enumerate() {
        let p: Publish = match s.report {
            Report::Stage(st) => {
                let out = with_offer(bus.telemetry_sender(st)?, &mut offers);
                Box::new(move |b, d| deliver_latest::<Telemetry>(&out, b, d))
            }
            Report::Actuator => {
                let out = with_offer(bus.actuator_telemetry_sender()?, &mut offers);
                Box::new(move |b, d| deliver_latest::<ActuatorTelemetry>(&out, b, d))
            }
            Report::Bridge => {
                let out = with_offer(bus.bridge_telemetry_sender(&s.from)?, &mut offers);
                Box::new(move |b, d| deliver_latest::<BridgeTelemetry>(&out, b, d))
            }
            Report::Preview => {
                let out = with_offer(bus.preview_sender()?, &mut offers);
                Box::new(move |b, d| deliver_latest::<PreviewMsg>(&out, b, d))
            }
            Report::Ticks => {
                let out = with_offer(bus.tick_sender()?, &mut offers);
                Box::new(move |b, d| deliver_latest::<TickMsg>(&out, b, d))
            }
            Report::Events => {
                let out = with_offer(bus.host_event_sender(&s.from)?, &mut offers);
                // A restarted sending bridge replays its host's last 16 events (the log's
                // history), and every bridge repeats them for late joiners: deliver each
                // event once, by its stamp in the sender's clock.
                let mut newest_ns = 0u64;
                Box::new(move |b, d| match from_bytes::<EventMsg>(b) {
                    Some(e) if e.t_ns <= newest_ns => true,
                    Some(e) => {
                        newest_ns = e.t_ns;
                        deliver_latest::<EventMsg>(&out, b, d)
                    }
                    None => false,
                })
            }
        };
        let tx = tx.clone();
        let stats = ctx.stats.clone();
        subs.push(
            ctx.session
                .declare_subscriber(s.service.clone())
                .callback(move |sample| {
                    let b = sample.payload().to_bytes().into_owned();
                    add(&stats.bytes_received, b.len() as u64);
                    if tx.try_send((i, b)).is_err() {
                        add(&stats.dropped, 1);
                    }
                })
                .wait()
                .map_err(zerr)?,
        );
        publish.push((s.from, p));
    }
    drop(tx);
    while !ctx.stopped() {
        if offered.elapsed() >= HEARTBEAT {
            offers.iter().for_each(|o| o());
            offered = Instant::now();
        }
        let (i, b) = match rx.recv_timeout(HEARTBEAT) {
            Ok(m) => m,
            Err(RecvTimeoutError::Timeout) => continue,
            Err(RecvTimeoutError::Disconnected) => break,
        };
        let (from, p) = &mut publish[i];
        match ctx.clocks.delta_for(from, &ctx.view) {
            Some(d) => {
                p(&b, d);
            }
            None => add(&ctx.stats.unsynced, 1),
        }
    }
    drop(subs);
    Ok(())
}

fn deliver_latest<T: Stamped + Msg>(out: &Sender<T>, b: &[u8], delta_ns: i64) -> bool {
    match from_bytes::<T>(b) {
        Some(mut m) => {
            m.shift_stamps(delta_ns);
            out.send(m).is_ok()
        }
        None => false,
    }
}
