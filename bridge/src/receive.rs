//! The receiving side of a data stream: take what arrives, judge it (`credit` for lossless
//! streams), hold it for the clock, publish it to the local consumer, grant.

use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::Result;
use crossbeam_channel::{bounded, Receiver as Chan, Sender as ChanTx, TrySendError};
use x2c_shared::bus::{Bus, FrameSender, Sender};
use x2c_shared::msg::{from_bytes, ControlMsg, FrameHeader, GroundTruthMsg, Stamped};
use zenoh::bytes::ZBytes;
use zenoh::qos::Priority;
use zenoh::Wait;

use crate::clock::{Clocks, Fit};
use crate::credit::{self, Header, Verdict};
use crate::plan::{DataStream, Delivery, Payload};
use crate::streams::{add, topic, zerr, Ctx, Stats, HEARTBEAT, STOP_CHECK};
use crate::wire::{Credit, Meta};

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
            Sink::Controls(tx) => {
                let b = z.to_bytes();
                let Some(mut m) = from_bytes::<ControlMsg>(&b) else {
                    return Ok(Taken::Malformed);
                };
                m.shift_stamps(delta_ns);
                tx.send_counted(m)?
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
) -> Result<(zenoh::pubsub::Subscriber<()>, Chan<TokenEvent>)> {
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
    let mut granted = state.grant();
    let mut last_arrival = Instant::now();
    let mut counted = (0u64, 0u64);
    let mut second_sender = x2c_shared::ratelimit::Every::new(Duration::from_secs(5));
    while !ctx.stopped() {
        // Lazy but exact acknowledgement (`credit`, "Grants"): at once for anything but an
        // in-order delivery, else once half the window is delivered, else on the heartbeat;
        // the heartbeat slows down while the stream is quiet.
        let beat = credit::heartbeat_ns(
            last_arrival.elapsed().as_nanos() as u64,
            state.rewind_pending(now()),
        );
        let beat = Duration::from_nanos(beat);
        crossbeam_channel::select! {
            recv(token_rx) -> t => if let Ok((epoch, up)) = t {
                state.on_token(epoch, up, now());
                send_grant(&state);
                granted = state.grant();
                last_grant = Instant::now();
            },
            recv(rx) -> m => {
                let Ok((meta, bytes)) = m else { break };
                last_arrival = Instant::now();
                let h = Header { epoch: meta.epoch, seq: meta.seq, oldest: meta.oldest };
                let verdict = state.on_message(h, now());
                let delivered_in_order = verdict == Verdict::Deliver;
                match verdict {
                    Verdict::Deliver => {
                        let Some(d) = hold_for_clock(ctx, &s.from, meta.sent_ns, || send_grant(&state)) else {
                            break;
                        };
                        match sink.deliver(&bytes, d)? {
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
                let g = state.grant();
                if credit::grant_now(&granted, &g, delivered_in_order) {
                    send_grant(&state);
                    granted = g;
                    last_grant = Instant::now();
                }
            },
            default(beat) => {},
        }
        if last_grant.elapsed() >= beat {
            state.tick(now());
            send_grant(&state);
            granted = state.grant();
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
            default(STOP_CHECK) => continue,
        };
        match gate.admit(meta.epoch, now()) {
            credit::Admit::Refused => {
                add(&ctx.stats.refused_epochs, 1);
                continue;
            }
            // Ground truth is advisory: what it loses in transit is dropped, as what does not
            // fit its queue; `lost` counts the data streams' losses.
            credit::Admit::Same if meta.seq > next && s.delivery == Delivery::Fifo => {
                add(&ctx.stats.dropped, meta.seq - next)
            }
            credit::Admit::Same if meta.seq > next => add(&ctx.stats.lost, meta.seq - next),
            _ => {}
        }
        next = meta.seq + 1;
        let Some(d) = ctx.clocks.delta_for(&s.from, &ctx.view) else {
            add(&ctx.stats.unsynced, 1);
            continue;
        };
        match Clocks::judge(meta.sent_ns, d, now()) {
            Fit::Fits => {}
            Fit::Late => ctx.clocks.want(),
            Fit::Future => {
                // Dropped, not mistranslated; the clock loop checks at once.
                ctx.clocks.want();
                add(&ctx.stats.unsynced, 1);
                continue;
            }
        }
        match sink.deliver(&bytes, d)? {
            Taken::Yes => add(&ctx.stats.received, 1),
            Taken::No => add(&ctx.stats.undelivered, 1),
            Taken::Malformed => add(&ctx.stats.dropped, 1),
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
