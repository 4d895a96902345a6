//! The sending side of a data stream: read the local producer, number, keep until
//! acknowledged (`credit`), put on Zenoh.

use std::sync::atomic::Ordering;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use anyhow::Result;
use crossbeam_channel::bounded;
use x2c_shared::admit::Admission;
use x2c_shared::bus::{Bus, FrameReceiver, Receiver};
use x2c_shared::msg::{as_bytes, ControlMsg, FrameHeader, GroundTruthMsg, Stamped};
use zenoh::bytes::ZBytes;
use zenoh::qos::{CongestionControl, Priority};
use zenoh::Wait;

use crate::credit::{self, Header};
use crate::plan::{DataStream, Delivery, Payload};
use crate::streams::{add, topic, zerr, Ctx, Stats, HEARTBEAT, IDLE, STOP_CHECK};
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
    let mut out = Outlet::open(&ctx, &s)?;
    let mut state = credit::Sender::<ZBytes>::new(ctx.epoch);
    if credited && !out.wait_for_consumer(&ctx, &s, &mut state) {
        return Ok(()); // stopped first
    }
    let mut source = Source::open(&ctx, &bus, &s)?;
    let mut seq = 0u64;
    while !ctx.stopped() {
        if credited {
            out.take_grant(&mut state);
            while let Some((h, b)) = state.next_resend(x2c_shared::time::monotonic_ns()) {
                let b = b.clone();
                out.put(&ctx, &s, b, h);
                add(&ctx.stats.resent, 1);
            }
            if !state.can_take() {
                let _ = out.bell.recv_timeout(IDLE);
                continue;
            }
        }
        let Some(bytes) = source.take(
            s.delivery == Delivery::Newest,
            ctx.view.offset_ns(),
            &ctx.stats,
        )?
        else {
            // Messages in flight wait on the resend timer (`credit::RTO_NS`); otherwise the
            // local producer's next message wakes this thread.
            source.wait(if credited && state.in_flight() > 0 {
                IDLE
            } else {
                STOP_CHECK
            });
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
        out.put(&ctx, &s, bytes, h);
    }
    Ok(())
}

/// A stream's Zenoh side on the sending host: its publisher, the subscriber of the
/// receiver's credits (the newest grant kept, a bell rung on each) and the put-failure
/// rate limit.
struct Outlet {
    publisher: zenoh::pubsub::Publisher<'static>,
    _credits: zenoh::pubsub::Subscriber<()>,
    grants: Arc<Grants>,
    bell: crossbeam_channel::Receiver<()>,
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
        let grants = Arc::new(Grants::default());
        let (bell_tx, bell) = bounded::<()>(1);
        let g = grants.clone();
        let credits = ctx
            .session
            .declare_subscriber(ctx.plan.credit_key(s))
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
        if let Some(g) = self.grants.newest.lock().ok().and_then(|mut g| g.take()) {
            state.on_grant(g, x2c_shared::time::monotonic_ns());
        }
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
            let _ = self.bell.recv_timeout(HEARTBEAT);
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
