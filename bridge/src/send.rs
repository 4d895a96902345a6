//! The sending side of a data stream: read the local producer, number, keep until
//! acknowledged (`credit`), put on Zenoh.

use std::sync::atomic::Ordering;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use anyhow::Result;
use x2c_shared::admit::Admission;
use x2c_shared::bus::{Bus, Doorbell, FrameReceiver, Receiver};
use x2c_shared::msg::{as_bytes, ControlMsg, FrameHeader, GroundTruthMsg, Stamped};
use zenoh::bytes::ZBytes;
use zenoh::qos::{CongestionControl, Priority};
use zenoh::Wait;

use crate::credit::{self, Header};
use crate::plan::{DataStream, Delivery, Payload};
use crate::streams::{add, topic, zerr, Ctx, Stats, HEARTBEAT, STOP_FALLBACK};
use crate::wire::{Credit, Meta};

fn priority_of(p: Payload) -> Priority {
    match p {
        Payload::Controls => Priority::RealTime,
        Payload::Truth => Priority::Data,
        Payload::Frames { .. } => Priority::DataLow,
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
            // Replaying: after a restart of this bridge, the vectors its predecessor held
            // come again from the producer's history (duplicates are dropped downstream).
            Payload::Controls => Source::Controls(
                bus.replaying_receiver(&s.service)?,
                Admission::new(ctx.supervisor_pid, "x2c-regress"),
            ),
            Payload::Truth => Source::Truth(bus.advisory_receiver(&s.service)?),
        })
    }

    /// Sleeps until the producer's next message, `bell`, or `until_ns` (capped at
    /// [`STOP_FALLBACK`]).
    fn sleep(&self, bell: &Doorbell, until_ns: Option<u64>) {
        let fallback = x2c_shared::time::monotonic_ns() + STOP_FALLBACK.as_nanos() as u64;
        let until = Some(until_ns.map_or(fallback, |t| t.min(fallback)));
        match self {
            Source::Frames(rx) => rx.sleep_until(Some(bell), until),
            Source::Controls(rx, _) => rx.sleep_until(Some(bell), until),
            Source::Truth(rx) => rx.sleep_until(Some(bell), until),
        };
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

fn lock(g: &Mutex<Grants>) -> std::sync::MutexGuard<'_, Grants> {
    // A panic while holding it ends the bridge anyway; the grant inside is still whole.
    g.lock().unwrap_or_else(|p| p.into_inner())
}

/// What a stream's credit subscriber leaves for its thread, under one lock so that a grant
/// and the thread's going to sleep cannot miss each other.
#[derive(Default)]
struct Grants {
    /// The newest grant not yet taken.
    newest: Option<credit::Grant>,
    /// The last grant the callback saw (for [`credit::asks`]).
    seen: Option<credit::Grant>,
    /// The thread sleeps until a grant comes (its window is full, a resend waits for the
    /// receiver, or its oldest message is overdue): the next grant rings it.
    wanted: bool,
}

/// Whether a grant just stored must wake the stream's thread: one it waits for, or one that
/// asks for a resend. Any other waits until the thread next looks (its next message, its
/// resend time): at 30 Hz a grant every second vector, none of which need wake it.
fn rings(g: &mut Grants, grant: credit::Grant) -> bool {
    let ring = g.wanted || credit::asks(g.seen.as_ref(), &grant);
    g.seen = Some(grant);
    g.newest = Some(grant);
    ring
}

/// While nothing may be taken (`credit::Sender::can_take` false): whether every grant must ring
/// the thread. With the receiver ready, yes (an acknowledgement frees the window); without,
/// only the grant that says it is ready again matters, and that one rings by itself
/// (`credit::asks`), so the thread sleeps through the receiver's heartbeats (it used to wake
/// at each one while its receiver's consumer was gone).
fn blocked_wants_every_grant<T>(state: &credit::Sender<T>) -> bool {
    state.ready()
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
    let mut out = Outlet::open(&ctx, &s)?;
    ctx.stop.on_stop(Box::new(out.bell.ringer()));
    let mut state = credit::Sender::<ZBytes>::new(ctx.epoch);
    if credited && !out.wait_for_consumer(&ctx, &s, &mut state) {
        return Ok(()); // stopped first
    }
    let mut source = Source::open(&ctx, &bus, &s)?;
    let mut seq = 0u64;
    // When the thread last woke from a sleep (for the hop stamps, `crate::hops`).
    let mut woke_ns = 0u64;
    while !ctx.stopped() {
        if credited {
            out.take_grant(&mut state);
            while let Some((h, b)) = state.next_resend(x2c_shared::time::monotonic_ns()) {
                let b = b.clone();
                out.put(&ctx, &s, b, h);
                add(&ctx.stats.resent, 1);
            }
            if !state.can_take() {
                // Nothing may be taken until a grant comes, and it rings.
                if out.want_grant(blocked_wants_every_grant(&state)) {
                    source.sleep(&out.bell, None);
                    woke_ns = x2c_shared::time::monotonic_ns();
                }
                continue;
            }
        }
        let Some(bytes) = source.take(
            s.delivery == Delivery::Newest,
            ctx.view.offset_ns(),
            &ctx.stats,
        )?
        else {
            // The local producer's next message wakes this thread, and so does the stop. With
            // messages in flight, also the oldest one's resend time (`credit::RTO_NS`): a
            // grant then acknowledges it, or, once it is overdue, the next grant resends it.
            let due = credited.then(|| state.resend_due_ns()).flatten();
            let overdue = due.is_some_and(|t| t <= x2c_shared::time::monotonic_ns());
            if out.want_grant(overdue) {
                source.sleep(&out.bell, due.filter(|_| !overdue));
                woke_ns = x2c_shared::time::monotonic_ns();
            }
            continue;
        };
        let bytes = ZBytes::from(bytes);
        let h = if credited {
            state.push(bytes.clone(), x2c_shared::time::monotonic_ns())
        } else {
            seq += 1;
            Header {
                epoch: ctx.epoch,
                seq,
                oldest: seq,
            }
        };
        let hops = ctx.hops.as_ref().filter(|_| s.payload == Payload::Controls);
        let put_ns = hops.map_or(0, |_| x2c_shared::time::monotonic_ns());
        let sent_seq = h.seq;
        out.put(&ctx, &s, bytes, h);
        if let Some(log) = hops {
            log.record(crate::hops::Row::Sent {
                seq: sent_seq,
                woke_ns: std::mem::take(&mut woke_ns),
                put_ns,
                put_done_ns: x2c_shared::time::monotonic_ns(),
            });
        }
    }
    Ok(())
}

/// A stream's Zenoh side on the sending host: its publisher, the subscriber of the
/// receiver's credits (the newest grant kept; the thread's bell rung when it matters,
/// [`rings`]) and the put-failure rate limit.
struct Outlet {
    publisher: zenoh::pubsub::Publisher<'static>,
    _credits: zenoh::pubsub::Subscriber<()>,
    grants: Arc<Mutex<Grants>>,
    /// What wakes the stream's thread besides its producer: a grant it needs, the stop.
    bell: Doorbell,
    put_failures: x2c_shared::ratelimit::Every,
}

impl Outlet {
    fn open(ctx: &Ctx, s: &DataStream) -> Result<Outlet> {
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
        let grants = Arc::new(Mutex::new(Grants::default()));
        let bell = Doorbell::new()?;
        let (g, ring) = (grants.clone(), bell.ringer());
        let credits = ctx
            .session
            .declare_subscriber(ctx.plan.credit_key(s))
            .callback(move |sample| {
                if let Some(Credit(c)) = Credit::decode(&sample.payload().to_bytes()) {
                    let wake = rings(&mut lock(&g), c);
                    if wake {
                        ring();
                    }
                }
            })
            .wait()
            .map_err(zerr)?;
        Ok(Outlet {
            publisher,
            _credits: credits,
            grants,
            bell,
            // A put that fails (the session to the peer is going down) is not the bridge's
            // end: a credited message stays unacknowledged and is resent once the receiver is
            // back; an uncredited one is a gap the receiver counts.
            put_failures: x2c_shared::ratelimit::Every::new(Duration::from_secs(5)),
        })
    }

    /// Hands the newest grant (if one came) to the credit state.
    fn take_grant(&self, state: &mut credit::Sender<ZBytes>) {
        if let Some(g) = lock(&self.grants).newest.take() {
            state.on_grant(g, x2c_shared::time::monotonic_ns());
        }
    }

    /// Before the thread sleeps: whether the next grant must ring it (`wanted`). False if a
    /// grant came since the thread last looked: it takes that one first, without sleeping.
    fn want_grant(&self, wanted: bool) -> bool {
        let mut g = lock(&self.grants);
        g.wanted = wanted;
        g.newest.is_none()
    }

    /// Credited: waits until the receiving bridge's consumer exists (its first grant). False
    /// if the bridge stopped first.
    fn wait_for_consumer(
        &self,
        ctx: &Ctx,
        s: &DataStream,
        state: &mut credit::Sender<ZBytes>,
    ) -> bool {
        tracing::info!(stream = %s.service, to = %s.to, "waiting for the consumer host");
        while !state.ready() {
            if ctx.stopped() {
                return false;
            }
            if self.want_grant(true) {
                let _ = self.bell.wait(HEARTBEAT);
            }
            self.take_grant(state);
        }
        tracing::info!(stream = %s.service, to = %s.to, "consumer host ready");
        ctx.awaiting_consumers.fetch_sub(1, Ordering::Relaxed);
        true
    }

    /// One message to the consuming host, with its credit header and send stamp attached.
    fn put(&mut self, ctx: &Ctx, s: &DataStream, bytes: ZBytes, h: Header) {
        let n = bytes.len() as u64;
        let meta = Meta {
            epoch: h.epoch,
            seq: h.seq,
            oldest: h.oldest,
            sent_ns: ctx.view.now_ns(),
        };
        match self.publisher.put(bytes).attachment(meta.encode()).wait() {
            Ok(()) => {
                add(&ctx.stats.sent, 1);
                add(&ctx.stats.bytes_sent, n);
            }
            Err(e) => {
                if let Some(held) = self.put_failures.allow() {
                    tracing::warn!(
                        stream = %s.service,
                        seq = h.seq,
                        to = %s.to,
                        error = %e,
                        held_back = (held > 0).then_some(held),
                        "sending to the consumer host failed"
                    );
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn grant(acked: u64, rewinds: u64, ready: bool) -> credit::Grant {
        credit::Grant {
            receiver: 9,
            sender: 1,
            acked,
            rewinds,
            ready,
        }
    }

    #[test]
    fn only_a_grant_the_thread_waits_for_or_one_that_asks_for_a_resend_rings_it() {
        let mut g = Grants::default();
        assert!(rings(&mut g, grant(0, 0, false)), "the first grant");
        assert!(
            rings(&mut g, grant(0, 0, true)),
            "the consumer became ready"
        );
        assert!(
            !rings(&mut g, grant(2, 0, true)),
            "an acknowledgement alone waits"
        );
        assert!(!rings(&mut g, grant(4, 0, true)));
        assert_eq!(g.newest, Some(grant(4, 0, true)), "the newest is kept");
        assert!(rings(&mut g, grant(4, 1, true)), "a rewind");
        g.wanted = true;
        assert!(
            rings(&mut g, grant(6, 1, true)),
            "the thread waits for a grant"
        );
    }

    #[test]
    fn a_sender_whose_receiver_is_not_ready_sleeps_through_its_heartbeats() {
        let (mut s, mut g) = (credit::Sender::<u8>::new(1), Grants::default());
        let take = |s: &mut credit::Sender<u8>, g: &mut Grants, grant| {
            g.wanted = !s.can_take() && blocked_wants_every_grant(s);
            let rung = rings(g, grant);
            s.on_grant(grant, 0);
            rung
        };
        assert!(take(&mut s, &mut g, grant(0, 0, true)), "the first grant");
        for m in 0..credit::WINDOW as u8 {
            s.push(m, 0);
        }
        assert!(!s.can_take(), "the window is full");
        assert!(
            take(&mut s, &mut g, grant(0, 0, true)),
            "a full window waits for every grant"
        );
        assert!(
            take(&mut s, &mut g, grant(0, 0, false)),
            "its consumer went"
        );
        for _ in 0..3 {
            assert!(
                !take(&mut s, &mut g, grant(0, 0, false)),
                "a heartbeat of a receiver that is not ready"
            );
        }
        assert!(take(&mut s, &mut g, grant(0, 0, true)), "ready again");
    }

    #[test]
    fn a_messages_resend_time_is_its_send_plus_the_timeout_and_none_once_acknowledged() {
        let mut s = credit::Sender::<u8>::new(1);
        assert_eq!(s.resend_due_ns(), None);
        s.on_grant(
            credit::Grant {
                sender: 1,
                ..grant(0, 0, true)
            },
            0,
        );
        s.push(1, 1_000);
        s.push(2, 5_000);
        assert_eq!(
            s.resend_due_ns(),
            Some(1_000 + credit::RTO_NS),
            "the oldest's"
        );
        s.on_grant(grant(1, 0, true), 6_000);
        assert_eq!(s.resend_due_ns(), Some(5_000 + credit::RTO_NS));
        s.on_grant(grant(2, 0, true), 7_000);
        assert_eq!(s.resend_due_ns(), None);
    }
}
