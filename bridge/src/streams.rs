//! The threads that move data streams (frames, control vectors, ground truth) between a
//! host's iceoryx2 bus and Zenoh. One thread per stream and direction, each with its own
//! iceoryx2 node (ports are not thread-safe), so a stream that waits (back-pressure, a full
//! credit window) holds up no other stream, and control vectors never queue behind frames.
//! Zenoh callbacks only hand over (`try_send`, or the one-slot mailbox): none ever blocks.
//!
//! Lossless streams follow the credit protocol (`credit`); realtime streams keep the newest
//! message (a one-slot mailbox that overwrites, each overwrite counted); ground truth is
//! advisory (in order, what does not fit is counted).
//!
//! Copies: the frame path inside a host is zero-copy; across hosts a frame is copied out of
//! shared memory into the buffer Zenoh sends (kept, without another copy, until acknowledged),
//! and on the other host from the received buffer into a loaned shared-memory sample (a second
//! copy only where Zenoh received the frame in fragments and must join them first).

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use crossbeam_channel::{bounded, Receiver as Chan, Sender as ChanTx, TrySendError};
use x2c_shared::admit::Admission;
use x2c_shared::bus::{Bus, FrameReceiver, FrameSender, Receiver, Sender};
use x2c_shared::config::DeliveryMode;
use x2c_shared::msg::{as_bytes, from_bytes, ControlMsg, FrameHeader, GroundTruthMsg, Stamped};
use zenoh::bytes::ZBytes;
use zenoh::qos::{CongestionControl, Priority};
use zenoh::Wait;

use crate::clock::{ClockView, Clocks};
use crate::credit::{self, Header, Verdict};
use crate::plan::{DataStream, Delivery, Payload, Plan};
use crate::wire::{Credit, Meta};

/// How often a receiving bridge repeats its grant while nothing arrives.
pub const HEARTBEAT: Duration = Duration::from_millis(100);
/// How often idle loops look at the stop flag.
const IDLE: Duration = Duration::from_millis(20);

/// Counters of one bridge, shared by its threads (they go into `BridgeTelemetry`).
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
    pub undelivered: AtomicU64,
    pub duplicates: AtomicU64,
    pub resent: AtomicU64,
    pub refused_epochs: AtomicU64,
    pub overwritten: AtomicU64,
}

pub fn add(c: &AtomicU64, n: u64) {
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
    /// This run's epoch (see [`Meta::epoch`]); also its liveliness token's.
    pub epoch: u64,
    /// Credited streams this bridge sends whose remote consumer is not there yet: until it is
    /// 0 the bridge reports `starting`, so its supervisor starts no local stage before the
    /// other host can take what they produce (their first frames would otherwise wait, and
    /// reach the actuator too old to follow).
    pub awaiting_consumers: std::sync::atomic::AtomicUsize,
}

impl Ctx {
    pub fn bus(&self, what: &str) -> Result<Bus> {
        Bus::open_on(
            &self.plan.pipeline,
            Some(&self.plan.host),
            &format!("x2c-bridge-{what}"),
            self.mode,
            self.block_timeout,
        )
        .with_context(|| format!("opening the bus for {what}"))
    }
    pub fn stopped(&self) -> bool {
        self.stop.load(Ordering::Relaxed)
    }
}

pub fn zerr(e: zenoh::Error) -> anyhow::Error {
    anyhow::anyhow!("zenoh: {e}")
}

fn priority_of(p: Payload) -> Priority {
    match p {
        Payload::Controls => Priority::RealTime,
        Payload::Truth => Priority::Data,
        Payload::Frames { .. } => Priority::DataLow,
    }
}

pub fn topic(service: &str) -> &str {
    service.rsplit('/').next().unwrap_or(service)
}

// ---------------------------------------------------------------------------------------
// Sending side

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

    /// The next message's bytes, stamps moved into the bridge's view. With `newest`,
    /// everything older than the newest queued message is skipped and counted.
    fn take(&mut self, newest: bool, view_ns: i64, stats: &Stats) -> Result<Option<Vec<u8>>> {
        let mut out = None;
        loop {
            let next = match self {
                Source::Frames(rx) => rx.try_recv()?.map(|sample| {
                    let mut h = *sample.user_header();
                    h.shift_stamps(view_ns);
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
                        m.shift_stamps(view_ns);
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

/// The newest grant of a stream's receiver, as its credit subscriber leaves it.
#[derive(Default)]
struct Grants {
    newest: Mutex<Option<credit::Grant>>,
}

/// Sends one local service to the host that consumes it (see `credit` for the protocol).
///
/// Credited: the local consumer port is made only once the receiving bridge says its own
/// consumer exists, so the producer's connect handshake completes only when the remote
/// consumer does. While the window is full nothing is taken from the local queue, so the
/// producer is back-pressured (bounded by its `block_timeout_ms`).
pub fn send_stream(ctx: Arc<Ctx>, s: DataStream) -> Result<()> {
    let bus = ctx.bus(&format!("out-{}", topic(&s.service)))?;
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
            if let Some(Credit(c)) = Credit::decode(&sample.payload().to_bytes()) {
                if let Ok(mut slot) = g.newest.lock() {
                    *slot = Some(c);
                }
                let _ = bell_tx.try_send(());
            }
        })
        .wait()
        .map_err(zerr)?;
    let mut state = credit::Sender::<ZBytes>::new(ctx.epoch);
    let take_grant = |state: &mut credit::Sender<ZBytes>| {
        if let Some(g) = grants.newest.lock().ok().and_then(|mut g| g.take()) {
            state.on_grant(g);
        }
    };
    if credited {
        tracing::info!(stream = %s.service, to = %s.to, "waiting for the consumer on host {}", s.to);
        while !state.ready() {
            if ctx.stopped() {
                return Ok(());
            }
            let _ = bell.recv_timeout(HEARTBEAT);
            take_grant(&mut state);
        }
        tracing::info!(stream = %s.service, to = %s.to, "consumer on host {} ready", s.to);
        ctx.awaiting_consumers.fetch_sub(1, Ordering::Relaxed);
    }
    let put = |bytes: ZBytes, h: Header| -> Result<()> {
        let n = bytes.len() as u64;
        let meta = Meta {
            epoch: h.epoch,
            seq: h.seq,
            oldest: h.oldest,
            sent_ns: ctx.view.now_ns(),
        };
        publisher
            .put(bytes)
            .attachment(meta.encode())
            .wait()
            .map_err(zerr)?;
        add(&ctx.stats.sent, 1);
        add(&ctx.stats.bytes_sent, n);
        Ok(())
    };
    let mut source = Source::open(&ctx, &bus, &s)?;
    let mut seq = 0u64;
    while !ctx.stopped() {
        if credited {
            take_grant(&mut state);
            while let Some((h, b)) = state.next_resend() {
                let b = b.clone();
                put(b, h)?;
                add(&ctx.stats.resent, 1);
            }
            if !state.can_take() {
                let _ = bell.recv_timeout(IDLE);
                continue;
            }
        }
        let Some(bytes) = source.take(
            s.delivery == Delivery::Newest,
            ctx.view.offset_ns(),
            &ctx.stats,
        )?
        else {
            source.wait(IDLE);
            continue;
        };
        let bytes = ZBytes::from(bytes);
        let h = if credited {
            state.push(bytes.clone())
        } else {
            seq += 1;
            Header {
                epoch: ctx.epoch,
                seq,
                oldest: seq,
            }
        };
        put(bytes, h)?;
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

/// What the local bus did with a message.
#[derive(Debug, PartialEq, Eq)]
enum Taken {
    Yes,
    /// No consumer took it (none connected, or each stayed full past `block_timeout_ms`).
    No,
    /// Not a message of this stream's layout: dropped.
    Malformed,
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

    /// Delivers one message, its stamps shifted by `delta_ns`.
    fn deliver(&self, b: &[u8], delta_ns: i64) -> Result<Taken> {
        let n = match self {
            Sink::Frames(tx) => {
                let hl = std::mem::size_of::<FrameHeader>();
                let Some(mut h) = b.get(..hl).and_then(from_bytes::<FrameHeader>) else {
                    return Ok(Taken::Malformed);
                };
                let pixels = &b[hl..];
                if h.payload_len() != pixels.len() {
                    return Ok(Taken::Malformed);
                }
                h.shift_stamps(delta_ns);
                // The copy from the received buffer into the loaned shared-memory sample.
                tx.send_with_counted(pixels.len(), |hdr, out| {
                    *hdr = h;
                    out.copy_from_slice(pixels);
                })?
            }
            Sink::Controls(tx) => {
                let Some(mut m) = from_bytes::<ControlMsg>(b) else {
                    return Ok(Taken::Malformed);
                };
                m.shift_stamps(delta_ns);
                tx.send_counted(m)?
            }
            Sink::Truth(tx) => {
                let Some(m) = from_bytes::<GroundTruthMsg>(b) else {
                    return Ok(Taken::Malformed);
                };
                tx.send_counted(m)?
            }
        };
        Ok(if n > 0 { Taken::Yes } else { Taken::No })
    }
}

/// What the Zenoh callback hands the stream's thread.
type Arrival = (Meta, ZBytes);

/// The callback's side of a stream's inbox: realtime keeps only the newest (overwriting, each
/// overwrite counted), the others queue and count what does not fit.
fn inbox(
    s: &DataStream,
    stats: Arc<Stats>,
) -> (impl Fn(Arrival) + Send + Sync + 'static, Chan<Arrival>) {
    let capacity = match s.delivery {
        Delivery::Credited => 4 * credit::WINDOW,
        Delivery::Newest => 1,
        Delivery::Fifo => 256,
    };
    let newest = s.delivery == Delivery::Newest;
    let (tx, rx): (ChanTx<Arrival>, Chan<Arrival>) = bounded(capacity);
    let evict = rx.clone();
    let put = move |a: Arrival| {
        let mut a = a;
        loop {
            match tx.try_send(a) {
                Ok(()) => return,
                Err(TrySendError::Full(back)) if newest => {
                    if evict.try_recv().is_ok() {
                        add(&stats.overwritten, 1);
                    }
                    a = back;
                }
                Err(_) => {
                    add(&stats.dropped, 1);
                    return;
                }
            }
        }
    };
    (put, rx)
}

/// The liveliness tokens of the sending host's bridges: (epoch, up).
fn watch_tokens(
    ctx: &Ctx,
    from: &str,
) -> Result<(zenoh::pubsub::Subscriber<()>, Chan<(u64, bool)>)> {
    let names = x2c_shared::bus::ServiceNames::new(&ctx.plan.pipeline);
    let (tx, rx) = bounded(64);
    let from_host = from.to_string();
    let sub = ctx
        .session
        .liveliness()
        .declare_subscriber(names.alive_any(from))
        .history(true)
        .callback(move |sample| {
            if let Some(epoch) = names.alive_epoch(&from_host, sample.key_expr().as_str()) {
                let up = sample.kind() == zenoh::sample::SampleKind::Put;
                let _ = tx.try_send((epoch, up));
            }
        })
        .wait()
        .map_err(zerr)?;
    Ok((sub, rx))
}

/// Receives one service from the host that produces it and publishes it to the local
/// consumer (see `credit` for the protocol of lossless streams).
pub fn receive_stream(ctx: Arc<Ctx>, s: DataStream) -> Result<()> {
    let bus = ctx.bus(&format!("in-{}", topic(&s.service)))?;
    let sink = Sink::open(&bus, &s)?;
    let stats = ctx.stats.clone();
    let (put, rx) = inbox(&s, stats.clone());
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
            add(&stats.bytes_received, sample.payload().len() as u64);
            put((meta, sample.payload().clone()));
        })
        .wait()
        .map_err(zerr)?;
    if s.delivery == Delivery::Credited {
        receive_credited(&ctx, &s, &sink, rx)
    } else {
        receive_uncredited(&ctx, &s, &sink, rx)
    }
}

fn now() -> u64 {
    x2c_shared::time::monotonic_ns()
}

/// The clock shift for a message of `from` sent at `sent_ns`, waiting while the estimate is
/// not good enough or the message does not fit it (a step): a fresh sample decides.
fn hold_for_clock(ctx: &Ctx, from: &str, sent_ns: u64, mut idle: impl FnMut()) -> Option<i64> {
    let mut checked = false;
    loop {
        if ctx.stopped() {
            return None;
        }
        let Some(d) = ctx.clocks.wait_delta_for(from, &ctx.view, HEARTBEAT) else {
            add(&ctx.stats.unsynced, 1);
            idle();
            continue;
        };
        if checked || Clocks::plausible(sent_ns, d, now()) {
            return Some(d);
        }
        // It does not fit: delayed, or the peer's clock stepped. A fresh sample tells; if
        // it reveals a step, the estimate is none until it settles and the loop waits.
        let n = ctx.clocks.added(from);
        ctx.clocks.wait_fresh(from, n, Duration::from_millis(500));
        checked = true;
    }
}

fn receive_credited(ctx: &Ctx, s: &DataStream, sink: &Sink, rx: Chan<Arrival>) -> Result<()> {
    let credit_pub = ctx
        .session
        .declare_publisher(ctx.plan.credit_key(s))
        .priority(Priority::RealTime)
        .express(true)
        .wait()
        .map_err(zerr)?;
    let (_tokens, token_rx) = watch_tokens(ctx, &s.from)?;
    let mut state = credit::Receiver::new(ctx.epoch);
    let send_grant = |state: &credit::Receiver| {
        let _ = credit_pub.put(Credit(state.grant()).encode()).wait();
    };
    while !sink.connected(HEARTBEAT) {
        if ctx.stopped() {
            return Ok(());
        }
        while let Ok((epoch, up)) = token_rx.try_recv() {
            state.on_token(epoch, up, now());
        }
        send_grant(&state);
    }
    state.set_ready(now());
    send_grant(&state);
    tracing::info!(stream = %s.service, from = %s.from, "local consumer connected");
    let mut last_grant = Instant::now();
    let mut counted = (0u64, 0u64);
    let mut second_sender = x2c_shared::ratelimit::Every::new(Duration::from_secs(5));
    while !ctx.stopped() {
        crossbeam_channel::select! {
            recv(token_rx) -> t => if let Ok((epoch, up)) = t {
                state.on_token(epoch, up, now());
                send_grant(&state);
            },
            recv(rx) -> m => {
                let Ok((meta, bytes)) = m else { break };
                let h = Header { epoch: meta.epoch, seq: meta.seq, oldest: meta.oldest };
                match state.on_message(h, now()) {
                    Verdict::Deliver => {
                        let Some(d) = hold_for_clock(ctx, &s.from, meta.sent_ns, || send_grant(&state)) else {
                            break;
                        };
                        match sink.deliver(&bytes.to_bytes(), d)? {
                            Taken::Yes => {
                                state.delivered(h.seq);
                                add(&ctx.stats.received, 1);
                            }
                            Taken::No => {
                                add(&ctx.stats.undelivered, 1);
                                state.undelivered(h.seq, now());
                            }
                            Taken::Malformed => {
                                tracing::warn!(stream = %s.service, from = %s.from, "a malformed message was dropped");
                                add(&ctx.stats.dropped, 1);
                                state.delivered(h.seq);
                            }
                        }
                    }
                    Verdict::Refused => {
                        if let Some(held) = second_sender.allow() {
                            tracing::warn!(
                                stream = %s.service,
                                epoch = meta.epoch,
                                "refused a second sending bridge of host {} while the first is alive{}",
                                s.from,
                                x2c_shared::ratelimit::held_note(held)
                            );
                        }
                    }
                    Verdict::Duplicate | Verdict::Early | Verdict::NotReady => {}
                }
                send_grant(&state);
                last_grant = Instant::now();
            },
            default(HEARTBEAT) => {},
        }
        if last_grant.elapsed() >= HEARTBEAT {
            state.tick(now());
            send_grant(&state);
            last_grant = Instant::now();
        }
        let c = (state.duplicates, state.refused);
        add(&ctx.stats.duplicates, c.0 - counted.0);
        add(&ctx.stats.refused_epochs, c.1 - counted.1);
        counted = c;
    }
    Ok(())
}

/// Realtime and advisory streams: no credit; gaps are counted lost, and a second sending
/// bridge's messages are refused while the first is alive (`credit::EpochGate`).
fn receive_uncredited(ctx: &Ctx, s: &DataStream, sink: &Sink, rx: Chan<Arrival>) -> Result<()> {
    let (_tokens, token_rx) = watch_tokens(ctx, &s.from)?;
    let mut gate = credit::EpochGate::default();
    while !sink.connected(HEARTBEAT) {
        if ctx.stopped() {
            return Ok(());
        }
    }
    tracing::info!(stream = %s.service, from = %s.from, "local consumer connected");
    let mut next = 0u64;
    while !ctx.stopped() {
        let (meta, bytes) = crossbeam_channel::select! {
            recv(token_rx) -> t => {
                if let Ok((epoch, up)) = t {
                    gate.on_token(epoch, up);
                }
                continue;
            },
            recv(rx) -> m => match m {
                Ok(m) => m,
                Err(_) => break,
            },
            default(HEARTBEAT) => continue,
        };
        match gate.admit(meta.epoch, now()) {
            credit::Admit::Refused => {
                add(&ctx.stats.refused_epochs, 1);
                continue;
            }
            credit::Admit::Same if meta.seq > next => add(&ctx.stats.lost, meta.seq - next),
            _ => {}
        }
        next = meta.seq + 1;
        let Some(d) = ctx.clocks.delta_for(&s.from, &ctx.view) else {
            add(&ctx.stats.unsynced, 1);
            continue;
        };
        if !Clocks::plausible(meta.sent_ns, d, now()) {
            // Dropped, not mistranslated; the clock loop checks at once.
            ctx.clocks.want();
            add(&ctx.stats.unsynced, 1);
            continue;
        }
        match sink.deliver(&bytes.to_bytes(), d)? {
            Taken::Yes => add(&ctx.stats.received, 1),
            Taken::No => add(&ctx.stats.undelivered, 1),
            Taken::Malformed => add(&ctx.stats.dropped, 1),
        }
    }
    Ok(())
}
