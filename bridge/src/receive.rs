//! The receiving side of a data stream: take what arrives, judge it (`credit` for lossless
//! streams), hold it for the clock, publish it to the local consumer, grant.

use std::sync::atomic::{AtomicUsize, Ordering as AtomicOrdering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::Result;
use crossbeam_channel::{bounded, Receiver as Chan, Sender as ChanTx, TrySendError};
use x2c_shared::bus::{Bus, FrameSender, MessageTap, Sender};
use x2c_shared::msg::{from_bytes, ControlMsg, FrameHeader, GroundTruthMsg, Stamped};
use zenoh::bytes::ZBytes;
use zenoh::qos::Priority;
use zenoh::Wait;

use crate::clock::{Clocks, Fit};
use crate::credit::{self, Header, Verdict};
use crate::plan::{DataStream, Delivery, Payload};
use crate::streams::{add, topic, zerr, Ctx, Stats, HEARTBEAT, STOP_FALLBACK};
use crate::wire::{Credit, Meta};

/// Publishes what arrived to the local consumer.
#[allow(clippy::large_enum_variant)] // one per stream thread, made once
enum Sink {
    Frames(FrameSender),
    /// The vectors, and their recording copy: on this host the bridge is the vectors'
    /// publisher, so a recorder here (`x2c record --mcap --host`) gets its copy from it, as it
    /// gets regress's on regress's host.
    Controls(Sender<ControlMsg>, MessageTap<ControlMsg>),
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
            Payload::Controls => Sink::Controls(
                bus.sender(&s.service)?,
                bus.message_tap::<ControlMsg>(&s.service)?,
            ),
            Payload::Truth => Sink::Truth(bus.advisory_sender(&s.service)?),
        })
    }

    /// Whether the local consumer is connected (waits up to `d` for it).
    fn connected(&self, d: Duration) -> bool {
        match self {
            Sink::Frames(tx) => tx.wait_for_consumers(1, d).is_ok(),
            Sink::Controls(tx, _) => tx.wait_for_consumers(1, d).is_ok(),
            Sink::Truth(tx) => tx.wait_for_consumers(1, d).is_ok(),
        }
    }

    /// Delivers one message, its stamps shifted by `delta_ns`.
    fn deliver(&self, z: &ZBytes, delta_ns: i64) -> Result<Taken> {
        let n = match self {
            Sink::Frames(tx) => {
                const HL: usize = std::mem::size_of::<FrameHeader>();
                let Some(px_len) = z.len().checked_sub(HL) else {
                    return Ok(Taken::Malformed);
                };
                // The header's few bytes may straddle two of Zenoh's slices: gathered here, on
                // the stack (this runs per frame).
                let mut head = [0u8; HL];
                copy_from(z, 0, &mut head);
                let Some(mut h) = from_bytes::<FrameHeader>(&head) else {
                    return Ok(Taken::Malformed);
                };
                if h.payload_len() != px_len {
                    return Ok(Taken::Malformed);
                }
                h.shift_stamps(delta_ns);
                // The one copy on receive: from Zenoh's buffers straight into the loaned
                // shared-memory sample, slice by slice (a frame Zenoh received in fragments is
                // never joined into a buffer of its own first).
                tx.send_with_counted(px_len, |hdr, out| {
                    *hdr = h;
                    copy_from(z, HL, out);
                })?
            }
            // Small messages: `to_bytes` borrows a single slice and joins only a fragmented one.
            Sink::Controls(tx, rec) => {
                let b = z.to_bytes();
                let Some(mut m) = from_bytes::<ControlMsg>(&b) else {
                    return Ok(Taken::Malformed);
                };
                m.shift_stamps(delta_ns);
                let n = tx.send_counted(m)?;
                // After the vector is the consumer's: the copy never stands before it.
                if n > 0 {
                    rec.copy(m);
                }
                n
            }
            Sink::Truth(tx) => {
                let Some(m) = from_bytes::<GroundTruthMsg>(&z.to_bytes()) else {
                    return Ok(Taken::Malformed);
                };
                tx.send_counted(m)?
            }
        };
        Ok(if n > 0 { Taken::Yes } else { Taken::No })
    }
}

impl Sink {
    /// [`Sink::deliver`] that never waits: `None` where it would have (a frame is not copied
    /// here; a lossless consumer is missing or full), nothing sent.
    fn try_deliver(&self, z: &ZBytes, delta_ns: i64) -> Result<Option<Taken>> {
        match self {
            Sink::Controls(tx, rec) => {
                // A new recorder's handshake may wait (bounded): the thread's to do, not
                // Zenoh's receive thread's.
                if rec.would_wait() {
                    return Ok(None);
                }
                let b = z.to_bytes();
                let Some(mut m) = from_bytes::<ControlMsg>(&b) else {
                    return Ok(Some(Taken::Malformed));
                };
                m.shift_stamps(delta_ns);
                let n = tx.try_send_counted(m)?;
                if n.is_some_and(|n| n > 0) {
                    rec.copy(m);
                }
                Ok(n.map(|n| if n > 0 { Taken::Yes } else { Taken::No }))
            }
            // Advisory: overflows oldest first, never waits.
            Sink::Truth(_) => self.deliver(z, delta_ns).map(Some),
            Sink::Frames(_) => Ok(None),
        }
    }
}

/// The hop stamps of a control vector delivered from Zenoh's callback (`crate::hops`):
/// (when the callback began, when its publish began).
fn hop_delivered(
    log: &crate::hops::HopLog,
    s: &DataStream,
    seq: u64,
    z: &ZBytes,
    (arrived_ns, publish_ns): (u64, u64),
) {
    if s.payload != Payload::Controls {
        return;
    }
    if let Some(m) = from_bytes::<ControlMsg>(&z.to_bytes()) {
        log.record(crate::hops::Row::Delivered {
            seq,
            msg_seq: m.seq,
            arrived_ns,
            publish_ns,
        });
    }
}

/// Copies `out.len()` bytes of `z`, from byte `skip` on, into `out`, slice by slice; `out` must
/// not be longer than what `z` holds from `skip`.
fn copy_from(z: &ZBytes, mut skip: usize, out: &mut [u8]) {
    let mut at = 0;
    for s in z.slices() {
        if at == out.len() {
            break;
        }
        if skip >= s.len() {
            skip -= s.len();
            continue;
        }
        let s = &s[skip..];
        skip = 0;
        let n = s.len().min(out.len() - at);
        out[at..at + n].copy_from_slice(&s[..n]);
        at += n;
    }
}

/// A sending bridge's liveliness token: (its epoch, up).
type TokenEvent = (u64, bool);

/// What the Zenoh callback hands the stream's thread.
type Arrival = (Meta, ZBytes);

/// What the inbox did with an arrival.
#[derive(Debug, PartialEq, Eq)]
enum Inboxed {
    Queued,
    /// Queued in place of the one it evicted (realtime keeps only the newest).
    Replaced,
    /// Did not fit: dropped and counted.
    Dropped,
}

/// The callback's side of a stream's inbox: realtime keeps only the newest (overwriting, each
/// overwrite counted), the others queue and count what does not fit.
fn inbox(
    s: &DataStream,
    stats: Arc<Stats>,
) -> (
    impl Fn(Arrival) -> Inboxed + Send + Sync + 'static,
    Chan<Arrival>,
) {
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
        let mut evicted = false;
        loop {
            match tx.try_send(a) {
                Ok(()) if evicted => return Inboxed::Replaced,
                Ok(()) => return Inboxed::Queued,
                Err(TrySendError::Full(back)) if newest => {
                    if evict.try_recv().is_ok() {
                        add(&stats.overwritten, 1);
                        evicted = true;
                    }
                    a = back;
                }
                Err(_) => {
                    add(&stats.dropped, 1);
                    return Inboxed::Dropped;
                }
            }
        }
    };
    (put, rx)
}

/// The liveliness tokens of the sending host's bridges on `s`'s lane: (epoch, up). The lane's
/// own: a cut of the frames' connection alone makes that session anew, and a frames stream
/// must see it.
fn watch_tokens(
    ctx: &Ctx,
    s: &DataStream,
) -> Result<(zenoh::pubsub::Subscriber<()>, Chan<TokenEvent>)> {
    let names = x2c_shared::bus::ServiceNames::new(&ctx.plan.pipeline);
    let (tx, rx) = bounded(64);
    let from = s.from.as_str();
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

/// Where a stream's judging state lives: the credit protocol's receiver, or the epoch gate and
/// the next sequence number of an uncredited stream.
#[allow(clippy::large_enum_variant)] // one per stream, made once
enum Judge {
    Credited {
        state: credit::Receiver,
        credit_pub: zenoh::pubsub::Publisher<'static>,
        /// The grant last sent, and when.
        granted: credit::Grant,
        last_grant: Instant,
        /// Duplicates and refusals already added to the bridge's counters.
        counted: (u64, u64),
        second_sender: x2c_shared::ratelimit::Every,
    },
    Uncredited {
        gate: credit::EpochGate,
        next: u64,
    },
}

/// What a stream's Zenoh callback and its thread share: the local port and the judging state.
///
/// A message takes one of two ways. The callback (Zenoh's receive thread) delivers it at once
/// when nothing can make it wait: the stream's thread holds nothing back, the message is next
/// in order, the clock estimate fits it, and the local consumer has room
/// (`Sender::try_send_counted`). That is the common case, and it costs no wake-up of a thread of
/// ours: a control vector crosses with Zenoh's wake-up on this side and the consumer's. Anything
/// else (a frame, a clock hold, a full or missing consumer) goes to the stream's thread in
/// order, which may wait as the protocol says; from then on the callback queues behind it
/// (`pending`) until the thread has caught up, so delivery order never changes.
struct Core {
    /// Declared before `_bus`: the ports go before the node that made them.
    sink: Sink,
    _bus: Bus,
    judge: Judge,
    /// Set by the thread once the local consumer is connected: the callback delivers only
    /// from then on (before, arrivals wait in the inbox as they always did).
    connected: bool,
    last_arrival: Instant,
    /// When Zenoh's callback began with the arrival it hands [`Core::fast`] (hop stamps).
    arrived_ns: u64,
    /// A bus error met in the callback: the thread ends the stream with it.
    failed: Option<anyhow::Error>,
}

/// [`Core`] made sendable.
///
/// iceoryx2's `ipc` ports count their shared parts with `Rc` (not atomically), so they are not
/// `Send`. This cell owns the stream's whole bus: the node and every port made from it, nothing
/// of it is shared with another object, and iceoryx2 keeps no thread-local state. The cell is
/// only ever reached through the `Mutex` of [`Shared`], so no two threads touch those counts at
/// once, and whichever thread drops the last `Arc` owns it alone by then.
struct Owned(Core);
// SAFETY: see the type's docs: every `Rc` inside is reachable only through this cell, and the
// cell only through one `Mutex`; iceoryx2 keeps no thread-local state.
unsafe impl Send for Owned {}

struct Shared {
    core: Mutex<Owned>,
    /// Arrivals handed to the thread and not yet done with: while above 0 the callback queues.
    pending: AtomicUsize,
    /// Rung by the callback when its delivery failed (`Core::failed`): the thread, asleep
    /// until an arrival, a token or the stop, ends the stream with that error at once.
    failed_bell: (
        crossbeam_channel::Sender<()>,
        crossbeam_channel::Receiver<()>,
    ),
}

impl Shared {
    fn lock(&self) -> std::sync::MutexGuard<'_, Owned> {
        // A panic while holding the lock ends the bridge anyway; its data is still whole.
        self.core.lock().unwrap_or_else(|p| p.into_inner())
    }
    fn done_one(&self) {
        self.pending.fetch_sub(1, AtomicOrdering::AcqRel);
    }
}

/// Receives one service from the host that produces it and publishes it to the local
/// consumer (see `credit` for the protocol of lossless streams, `Core` for who delivers).
pub fn receive_stream(ctx: Arc<Ctx>, s: DataStream) -> Result<()> {
    let bus = ctx.bus(&format!("in-{}", topic(&s.service)))?;
    let sink = Sink::open(&bus, &s)?;
    let judge = if s.delivery == Delivery::Credited {
        let credit_pub = ctx
            .session
            .declare_publisher(ctx.plan.credit_key(&s))
            .priority(Priority::RealTime)
            .express(true)
            .wait()
            .map_err(zerr)?;
        let state = credit::Receiver::new(ctx.epoch);
        Judge::Credited {
            granted: state.grant(),
            state,
            credit_pub,
            last_grant: Instant::now(),
            counted: (0, 0),
            second_sender: x2c_shared::ratelimit::Every::new(Duration::from_secs(5)),
        }
    } else {
        Judge::Uncredited {
            gate: credit::EpochGate::default(),
            next: 0,
        }
    };
    let shared = Arc::new(Shared {
        core: Mutex::new(Owned(Core {
            sink,
            _bus: bus,
            judge,
            connected: false,
            last_arrival: Instant::now(),
            arrived_ns: 0,
            failed: None,
        })),
        pending: AtomicUsize::new(0),
        failed_bell: crossbeam_channel::bounded(1),
    });
    let (put, rx) = inbox(&s, ctx.stats.clone());
    // Frames are copied on the stream's thread: 786 KB copied on Zenoh's receive thread would
    // hold up the credits, clock replies and e-stops behind it.
    let fast = !matches!(s.payload, Payload::Frames { .. });
    let (c, st, sh) = (ctx.clone(), s.clone(), shared.clone());
    let _sub = ctx
        .session
        .declare_subscriber(s.service.clone())
        .callback(move |sample| {
            let arrived_ns = if c.hops.is_some() { now() } else { 0 };
            let Some(meta) = sample
                .attachment()
                .and_then(|a| Meta::decode(&a.to_bytes()))
            else {
                return;
            };
            add(&c.stats.bytes_received, sample.payload().len() as u64);
            let a = (meta, sample.payload().clone());
            let queue = |a: Arrival| {
                sh.pending.fetch_add(1, AtomicOrdering::AcqRel);
                if put(a) != Inboxed::Queued {
                    sh.done_one();
                }
            };
            if !fast || sh.pending.load(AtomicOrdering::Acquire) > 0 {
                return queue(a);
            }
            // The thread holds the core (a heartbeat, a token): queue behind it.
            let Ok(mut core) = sh.core.try_lock() else {
                return queue(a);
            };
            if sh.pending.load(AtomicOrdering::Acquire) > 0 || !core.0.connected {
                return queue(a);
            }
            core.0.arrived_ns = arrived_ns;
            if !core.0.fast(&c, &st, &a) {
                // Queued while the core is held: the thread takes it next, in order.
                queue(a);
            }
            if core.0.failed.is_some() {
                let _ = sh.failed_bell.0.try_send(());
            }
        })
        .wait()
        .map_err(zerr)?;
    if s.delivery == Delivery::Credited {
        receive_credited(&ctx, &s, &shared, rx)
    } else {
        receive_uncredited(&ctx, &s, &shared, rx)
    }
}

fn now() -> u64 {
    x2c_shared::time::monotonic_ns()
}

/// The clock shift for a message of `from` sent at `sent_ns`, waiting while the estimate is
/// not good enough or the message comes "from the future" (a step forward): a fresh sample
/// decides. A message that looks old is delivered; the clock is checked at once.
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
        match Clocks::judge(sent_ns, d, now()) {
            Fit::Fits => return Some(d),
            Fit::Late => {
                ctx.clocks.want();
                return Some(d);
            }
            Fit::Future if checked => return Some(d),
            Fit::Future => {
                // If the fresh sample reveals a step, the estimate is none until it settles
                // and the loop waits for it.
                let n = ctx.clocks.added(from);
                ctx.clocks.wait_fresh(from, n, Duration::from_millis(500));
                checked = true;
            }
        }
    }
}

/// The clock shift for a message sent at `sent_ns`, if it fits the estimate now (the
/// callback's test: a message that needs a hold goes to the thread).
fn clock_fits_now(ctx: &Ctx, from: &str, sent_ns: u64) -> Option<i64> {
    let d = ctx.clocks.delta_for(from, &ctx.view)?;
    match Clocks::judge(sent_ns, d, now()) {
        Fit::Fits => Some(d),
        Fit::Late => {
            ctx.clocks.want();
            Some(d)
        }
        Fit::Future => None,
    }
}

impl Core {
    /// Judges a credited arrival (`credit::Receiver::on_message`).
    fn judge_credited(state: &mut credit::Receiver, meta: &Meta) -> (Header, Verdict) {
        let h = Header {
            epoch: meta.epoch,
            seq: meta.seq,
            oldest: meta.oldest,
        };
        (h, state.on_message(h, now()))
    }

    /// What the local bus did with credited message `seq`, in the state and the counters.
    fn took(state: &mut credit::Receiver, ctx: &Ctx, s: &DataStream, seq: u64, taken: Taken) {
        match taken {
            Taken::Yes => {
                state.delivered(seq);
                add(&ctx.stats.received, 1);
            }
            Taken::No => {
                add(&ctx.stats.undelivered, 1);
                state.undelivered(seq, now());
            }
            Taken::Malformed => {
                tracing::warn!(stream = %s.service, from = %s.from, "a malformed message was dropped");
                add(&ctx.stats.dropped, 1);
                state.delivered(seq);
            }
        }
    }

    /// The callback's way: judges and delivers `a` if nothing makes it wait (true), else
    /// leaves the state as it found it for the thread to do the same (false).
    fn fast(&mut self, ctx: &Ctx, s: &DataStream, a: &Arrival) -> bool {
        let (meta, bytes) = a;
        self.last_arrival = Instant::now();
        match &mut self.judge {
            Judge::Credited { state, .. } => {
                // Judging twice is harmless: a message found in order stays so until delivered.
                let (h, verdict) = Self::judge_credited(state, meta);
                if verdict == Verdict::Deliver {
                    let Some(d) = clock_fits_now(ctx, &s.from, meta.sent_ns) else {
                        return false;
                    };
                    let publish_ns = if ctx.hops.is_some() { now() } else { 0 };
                    match self.sink.try_deliver(bytes, d) {
                        Ok(Some(t @ (Taken::Yes | Taken::Malformed))) => {
                            if let (Some(log), Taken::Yes) = (&ctx.hops, &t) {
                                hop_delivered(log, s, h.seq, bytes, (self.arrived_ns, publish_ns));
                            }
                            Self::took(state, ctx, s, h.seq, t)
                        }
                        // The thread sends it, waiting as it may, and says what happened.
                        Ok(Some(Taken::No)) | Ok(None) | Err(_) => return false,
                    }
                } else {
                    self.judged(s, meta.epoch, verdict);
                }
                self.grant_after(verdict == Verdict::Deliver);
                true
            }
            Judge::Uncredited { .. } => {
                if let Err(e) = self.uncredited(ctx, s, meta, bytes) {
                    self.failed.get_or_insert(e);
                }
                true
            }
        }
    }

    /// Counts and reports what a verdict other than [`Verdict::Deliver`] says.
    fn judged(&mut self, s: &DataStream, epoch: u64, verdict: Verdict) {
        let Judge::Credited { second_sender, .. } = &mut self.judge else {
            return;
        };
        if verdict == Verdict::Refused {
            if let Some(held) = second_sender.allow() {
                tracing::warn!(
                    stream = %s.service,
                    epoch,
                    from = %s.from,
                    held_back = (held > 0).then_some(held),
                    "refused a second sending bridge of a host while the first is alive"
                );
            }
        }
    }

    /// After a message: the grant if it is due now (`credit::grant_now`).
    fn grant_after(&mut self, delivered_in_order: bool) {
        if let Judge::Credited { state, granted, .. } = &mut self.judge {
            let g = state.grant();
            if credit::grant_now(granted, &g, delivered_in_order) {
                self.send_grant();
            }
        }
    }

    fn send_grant(&mut self) {
        if let Judge::Credited {
            state,
            credit_pub,
            granted,
            last_grant,
            ..
        } = &mut self.judge
        {
            *granted = state.grant();
            *last_grant = Instant::now();
            let _ = credit_pub.put(Credit(*granted).encode()).wait();
        }
    }

    /// Adds what the credit state counted since the last call to the bridge's counters.
    fn count(&mut self, stats: &Stats) {
        if let Judge::Credited { state, counted, .. } = &mut self.judge {
            let c = (state.duplicates, state.refused);
            add(&stats.duplicates, c.0 - counted.0);
            add(&stats.refused_epochs, c.1 - counted.1);
            *counted = c;
        }
    }

    /// The thread's way for a credited message: as [`Core::fast`], but it may wait for the
    /// clock and for the local consumer.
    fn credited(&mut self, ctx: &Ctx, s: &DataStream, a: Arrival) -> Result<bool> {
        let (meta, bytes) = a;
        self.last_arrival = Instant::now();
        let Judge::Credited { state, .. } = &mut self.judge else {
            return Ok(true);
        };
        let (h, verdict) = Self::judge_credited(state, &meta);
        if verdict == Verdict::Deliver {
            let Some(d) = hold_for_clock(ctx, &s.from, meta.sent_ns, || self.send_grant()) else {
                return Ok(false);
            };
            let taken = self.sink.deliver(&bytes, d)?;
            if let Judge::Credited { state, .. } = &mut self.judge {
                Self::took(state, ctx, s, h.seq, taken);
            }
        } else {
            self.judged(s, meta.epoch, verdict);
        }
        self.grant_after(verdict == Verdict::Deliver);
        Ok(true)
    }

    /// An uncredited message (either way: it never waits): gaps counted lost, a second sending
    /// bridge refused while the first is alive, a message the clock cannot place dropped.
    fn uncredited(&mut self, ctx: &Ctx, s: &DataStream, meta: &Meta, bytes: &ZBytes) -> Result<()> {
        let Judge::Uncredited { gate, next } = &mut self.judge else {
            return Ok(());
        };
        match gate.admit(meta.epoch, now()) {
            credit::Admit::Refused => {
                add(&ctx.stats.refused_epochs, 1);
                return Ok(());
            }
            // Ground truth is advisory: what it loses in transit is dropped, as what does not
            // fit its queue; `lost` counts the data streams' losses.
            credit::Admit::Same if meta.seq > *next && s.delivery == Delivery::Fifo => {
                add(&ctx.stats.dropped, meta.seq - *next)
            }
            credit::Admit::Same if meta.seq > *next => add(&ctx.stats.lost, meta.seq - *next),
            _ => {}
        }
        *next = meta.seq + 1;
        let Some(d) = ctx.clocks.delta_for(&s.from, &ctx.view) else {
            add(&ctx.stats.unsynced, 1);
            return Ok(());
        };
        match Clocks::judge(meta.sent_ns, d, now()) {
            Fit::Fits => {}
            Fit::Late => ctx.clocks.want(),
            Fit::Future => {
                // Dropped, not mistranslated; the clock loop checks at once.
                ctx.clocks.want();
                add(&ctx.stats.unsynced, 1);
                return Ok(());
            }
        }
        match self.sink.deliver(bytes, d)? {
            Taken::Yes => add(&ctx.stats.received, 1),
            Taken::No => add(&ctx.stats.undelivered, 1),
            Taken::Malformed => add(&ctx.stats.dropped, 1),
        }
        Ok(())
    }
}

fn receive_credited(ctx: &Ctx, s: &DataStream, shared: &Shared, rx: Chan<Arrival>) -> Result<()> {
    let (_tokens, token_rx) = watch_tokens(ctx, s)?;
    loop {
        let mut core = shared.lock();
        let core = &mut core.0;
        if core.sink.connected(HEARTBEAT) {
            break;
        }
        if ctx.stopped() {
            return Ok(());
        }
        if let Judge::Credited { state, .. } = &mut core.judge {
            while let Ok((epoch, up)) = token_rx.try_recv() {
                state.on_token(epoch, up, now());
            }
        }
        core.send_grant();
    }
    {
        let mut core = shared.lock();
        let core = &mut core.0;
        if let Judge::Credited { state, .. } = &mut core.judge {
            state.set_ready(now());
        }
        core.send_grant();
        core.connected = true;
    }
    tracing::info!(stream = %s.service, from = %s.from, "local consumer connected");
    while !ctx.stopped() {
        // Lazy but exact acknowledgement (`credit`, "Grants"): at once for anything but an
        // in-order delivery, else once half the window is delivered, else on the heartbeat;
        // the heartbeat slows down while the stream is quiet.
        let beat = {
            let core = shared.lock();
            let Judge::Credited { state, .. } = &core.0.judge else {
                return Ok(());
            };
            credit::heartbeat_ns(
                core.0.last_arrival.elapsed().as_nanos() as u64,
                state.rewind_pending(now()),
            )
        };
        let beat = Duration::from_nanos(beat);
        crossbeam_channel::select! {
            recv(token_rx) -> t => if let Ok((epoch, up)) = t {
                let mut core = shared.lock();
                if let Judge::Credited { state, .. } = &mut core.0.judge {
                    state.on_token(epoch, up, now());
                }
                core.0.send_grant();
            },
            recv(rx) -> m => {
                let Ok(a) = m else { break };
                let mut core = shared.lock();
                let went_on = core.0.credited(ctx, s, a);
                shared.done_one();
                if !went_on? {
                    break;
                }
            },
            recv(ctx.stop.stopping) -> _ => {},
            default(beat) => {},
        }
        let mut core = shared.lock();
        let core = &mut core.0;
        if let Judge::Credited {
            state, last_grant, ..
        } = &mut core.judge
        {
            if last_grant.elapsed() >= beat {
                state.tick(now());
                core.send_grant();
            }
        }
        core.count(&ctx.stats);
    }
    Ok(())
}

/// Realtime and advisory streams: no credit; gaps are counted lost, and a second sending
/// bridge's messages are refused while the first is alive (`credit::EpochGate`).
fn receive_uncredited(ctx: &Ctx, s: &DataStream, shared: &Shared, rx: Chan<Arrival>) -> Result<()> {
    let (_tokens, token_rx) = watch_tokens(ctx, s)?;
    while !shared.lock().0.sink.connected(HEARTBEAT) {
        if ctx.stopped() {
            return Ok(());
        }
    }
    shared.lock().0.connected = true;
    tracing::info!(stream = %s.service, from = %s.from, "local consumer connected");
    while !ctx.stopped() {
        if let Some(e) = shared.lock().0.failed.take() {
            return Err(e);
        }
        crossbeam_channel::select! {
            recv(token_rx) -> t => {
                if let Ok((epoch, up)) = t {
                    if let Judge::Uncredited { gate, .. } = &mut shared.lock().0.judge {
                        gate.on_token(epoch, up);
                    }
                }
            },
            recv(rx) -> m => {
                let Ok((meta, bytes)) = m else { break };
                let r = shared.lock().0.uncredited(ctx, s, &meta, &bytes);
                shared.done_one();
                r?;
            },
            // The callback's delivery failed: the loop's top ends the stream with it.
            recv(shared.failed_bell.1) -> _ => {},
            recv(ctx.stop.stopping) -> _ => {},
            default(STOP_FALLBACK) => {},
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::atomic::Ordering;

    fn stream(delivery: Delivery) -> DataStream {
        DataStream {
            service: "x2c/t/controls".into(),
            from: "vision".into(),
            to: "robot".into(),
            payload: Payload::Controls,
            delivery,
        }
    }

    fn arrival(seq: u64) -> Arrival {
        let meta = Meta {
            epoch: 1,
            seq,
            oldest: seq,
            sent_ns: 0,
        };
        (meta, ZBytes::from(vec![seq as u8]))
    }

    #[test]
    fn copy_from_reads_across_slices_whatever_the_offset() {
        let data: Vec<u8> = (0..200u8).collect();
        let mut w = ZBytes::writer();
        for part in [&data[..7], &data[7..8], &data[8..120], &data[120..]] {
            w.append(ZBytes::from(part.to_vec()));
        }
        let z = w.finish();
        assert!(z.slices().count() > 1, "a fragmented message");
        for (skip, len) in [(0, 200), (5, 10), (7, 1), (3, 150), (119, 81), (0, 0)] {
            let mut out = vec![0u8; len];
            copy_from(&z, skip, &mut out);
            assert_eq!(out, data[skip..skip + len], "skip {skip} len {len}");
        }
    }

    #[test]
    fn realtime_keeps_the_newest_and_counts_every_overwrite() {
        let stats = Arc::new(Stats::default());
        let (put, rx) = inbox(&stream(Delivery::Newest), stats.clone());
        for seq in 1..=5 {
            put(arrival(seq));
        }
        let (meta, _) = rx.try_recv().expect("the newest");
        assert_eq!(meta.seq, 5);
        assert!(rx.try_recv().is_err(), "one slot");
        assert_eq!(stats.overwritten.load(Ordering::Relaxed), 4);
        assert_eq!(stats.dropped.load(Ordering::Relaxed), 0);
    }

    #[test]
    fn lossless_and_advisory_queue_in_order_and_count_what_does_not_fit() {
        let stats = Arc::new(Stats::default());
        let (put, rx) = inbox(&stream(Delivery::Credited), stats.clone());
        let room = 4 * credit::WINDOW as u64;
        for seq in 1..=room + 3 {
            put(arrival(seq));
        }
        let seqs: Vec<u64> = rx.try_iter().map(|(m, _)| m.seq).collect();
        assert_eq!(
            seqs,
            (1..=room).collect::<Vec<_>>(),
            "the oldest kept, in order"
        );
        assert_eq!(stats.dropped.load(Ordering::Relaxed), 3);
        assert_eq!(stats.overwritten.load(Ordering::Relaxed), 0);
    }
}
