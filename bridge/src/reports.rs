//! Reports (telemetry, preview, ticks, events): from the host that writes them to every
//! other host, so `x2c status` and `x2c monitor` on any host see the whole set. Latest-only
//! reports go when they change (and at least once a second, for late readers); the ticks and
//! the event log go message by message, in order, each on a thread of its own.

use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::Result;
use crossbeam_channel::{bounded, RecvTimeoutError};
use x2c_shared::bus::{Bus, Doorbell, Receiver, Sender};
use x2c_shared::msg::{
    as_bytes, from_bytes, ActuatorTelemetry, BridgeTelemetry, EventDedup, EventMsg, PreviewMsg,
    Stamped, Telemetry, TickMsg,
};
use zenoh::qos::{CongestionControl, Priority};
use zenoh::Wait;

use crate::clock::{Clocks, Fit};
use crate::plan::{Report, ReportStream};
use crate::streams::{add, topic, zerr, Ctx};
use crate::wire::Meta;

/// The message types a bridge reads and writes on iceoryx2.
pub trait Msg:
    iceoryx2::prelude::ZeroCopySend + std::fmt::Debug + Copy + Stamped + 'static
{
}
impl<T: iceoryx2::prelude::ZeroCopySend + std::fmt::Debug + Copy + Stamped + 'static> Msg for T {}

/// A latest-only report unchanged for this long is sent again anyway, for a late subscriber
/// (and the event log's recent events, likewise).
const REPEAT_UNCHANGED: Duration = Duration::from_secs(1);
/// How often the latest-only reports are looked at: as often as the most frequent of them is
/// made (the preview; telemetry is every 250 ms), since looking more often only wakes the
/// thread for nothing (it looked every 100 ms: 10 of an idle bridge's wake-ups a second, now
/// 5); a report crosses at most this late.
const REPORT_LOOK: Duration = Duration::from_nanos(x2c_shared::msg::PREVIEW_PERIOD_NS);
/// How often the latest-only reports are looked at after a look that found none fresh: a
/// set whose stages run makes telemetry four times a second, so this is an idle set (no stage,
/// or the bridge's own telemetry, once a second while nothing moves), where looking every
/// `REPORT_LOOK` was 4 of an idle bridge's ~45 wake-ups a second, at ~0.1 ms of CPU each on
/// this project's 2-core machine (BENCHMARKS, issue 31). The cost: the first report after a
/// quiet spell crosses up to this late; the unchanged ones still go again every
/// `REPEAT_UNCHANGED` (give or take a look).
const QUIET_LOOK: Duration = REPEAT_UNCHANGED;
/// How often the reports received from other hosts are offered again to late readers on this
/// host (the monitor): one that starts late sees their history within this.
const OFFER_PERIOD: Duration = Duration::from_millis(500);
/// Events a host that joins late still gets (the event log's history on iceoryx2).
const EVENT_HISTORY: usize = 16;

fn latest_bytes<T: Stamped + Msg>(rx: &Receiver<T>, view_ns: i64) -> Option<Vec<u8>> {
    let mut m = rx.latest().ok().flatten()?;
    m.shift_stamps(view_ns);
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
        oldest: 0,
        sent_ns: ctx.view.now_ns(),
    };
    if p.put(b).attachment(meta.encode()).wait().is_ok() {
        add(&ctx.stats.bytes_sent, n);
    }
}

/// Sends this host's latest-only reports (its stages' telemetry, the actuator's, its
/// bridge's, the preview) to the other hosts five times a second (`REPORT_LOOK`; once a second
/// while none is fresh, `QUIET_LOOK`), each only when it changed (or a second went by): newest
/// only, never waited for.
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
        let view = ctx.view;
        let read: Read = match s.report {
            Report::Stage(st) => {
                let rx = bus.telemetry_receiver(st)?;
                Box::new(move || latest_bytes::<Telemetry>(&rx, view.offset_ns()))
            }
            Report::Actuator => {
                let rx = bus.actuator_telemetry_receiver()?;
                Box::new(move || latest_bytes::<ActuatorTelemetry>(&rx, view.offset_ns()))
            }
            Report::Bridge => {
                let rx = bus.bridge_telemetry_receiver(&s.from)?;
                Box::new(move || latest_bytes::<BridgeTelemetry>(&rx, view.offset_ns()))
            }
            Report::Preview => {
                let rx = bus.preview_receiver()?;
                Box::new(move || latest_bytes::<PreviewMsg>(&rx, view.offset_ns()))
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
    let mut look = REPORT_LOOK;
    while !ctx.stopped() {
        // Until the next look, or the stop (its channel disconnects).
        crossbeam_channel::select! {
            recv(ctx.stop.stopping) -> _ => {},
            default(look) => {},
        }
        let mut any_fresh = false;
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
                any_fresh = true;
            }
            put_report(&ctx, &o.publisher, o.last.clone());
            o.last_sent = Some(Instant::now());
        }
        look = if any_fresh { REPORT_LOOK } else { QUIET_LOOK };
    }
    Ok(())
}

/// Sends every message of one of this host's in-order reports (the ticks, the supervisor's
/// events) as it is written, woken by its iceoryx2 event. Reliable and blocking under
/// congestion: its own thread, so it holds up nothing else.
pub fn send_feed(ctx: Arc<Ctx>, s: ReportStream) -> Result<()> {
    let bus = ctx.bus(&format!("out-{}", topic(&s.service)))?;
    let publisher = report_publisher(&ctx, &s, CongestionControl::Block)?;
    // Asleep on its listener until something is written, a repeat is due, or the stop rings.
    let bell = Doorbell::new()?;
    ctx.stop.on_stop(Box::new(bell.ringer()));
    let fallback =
        || x2c_shared::time::monotonic_ns() + crate::streams::STOP_FALLBACK.as_nanos() as u64;
    /// Sends everything `rx` holds; `keep` sees each message's bytes first.
    fn drain<T: Msg>(
        ctx: &Ctx,
        p: &zenoh::pubsub::Publisher<'static>,
        rx: &Receiver<T>,
        mut keep: impl FnMut(&[u8]),
    ) {
        while let Ok(Some(mut m)) = rx.try_recv() {
            m.shift_stamps(ctx.view.offset_ns());
            let b = as_bytes(&m).to_vec();
            keep(&b);
            put_report(ctx, p, b);
        }
    }
    match s.report {
        Report::Ticks => {
            let rx = bus.tick_receiver()?;
            while !ctx.stopped() {
                drain::<TickMsg>(&ctx, &publisher, &rx, |_| {});
                rx.sleep_until(Some(&bell), Some(fallback()));
            }
        }
        Report::Events => {
            // Zenoh keeps no history: a host that joins (or rejoins) later would miss what
            // happened before. The log's last 16 events go again every second; receivers
            // deliver each event once (by its log and index, `EventDedup`).
            let rx = bus.event_receiver()?;
            let mut recent: std::collections::VecDeque<Vec<u8>> = Default::default();
            let mut repeated = Instant::now();
            while !ctx.stopped() {
                drain::<EventMsg>(&ctx, &publisher, &rx, |b| {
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
                // With nothing to repeat (no event yet), only a new one or the stop wakes it.
                let until = if recent.is_empty() {
                    fallback()
                } else {
                    let repeat_ns = REPEAT_UNCHANGED
                        .saturating_sub(repeated.elapsed())
                        .as_nanos() as u64;
                    (x2c_shared::time::monotonic_ns() + repeat_ns).min(fallback())
                };
                rx.sleep_until(Some(&bell), Some(until));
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
    let (tx, rx) = bounded::<(usize, u64, Vec<u8>)>(256);
    let mut publish: Vec<(String, Publish)> = Vec::new();
    let mut subs = Vec::new();
    // What arrives here may come rarely (events, a finished run's last preview): hand each
    // service's history to its late readers (the monitor) now and then.
    let mut offers: Vec<Box<dyn Fn()>> = Vec::new();
    let mut offered = Instant::now();
    for (i, s) in streams.into_iter().enumerate() {
        let p = publisher_of(&bus, s.report, &s.from, &mut offers)?;
        let tx = tx.clone();
        let stats = ctx.stats.clone();
        subs.push(
            ctx.session
                .declare_subscriber(s.service.clone())
                .callback(move |sample| {
                    let Some(meta) = sample
                        .attachment()
                        .and_then(|a| Meta::decode(&a.to_bytes()))
                    else {
                        return;
                    };
                    let b = sample.payload().to_bytes().into_owned();
                    add(&stats.bytes_received, b.len() as u64);
                    if tx.try_send((i, meta.sent_ns, b)).is_err() {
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
        // Twice a second: a monitor that starts late sees the history within half a second.
        if offered.elapsed() >= OFFER_PERIOD {
            offers.iter().for_each(|o| o());
            offered = Instant::now();
        }
        let (i, sent_ns, b) = match rx.recv_timeout(OFFER_PERIOD.saturating_sub(offered.elapsed()))
        {
            Ok(m) => m,
            Err(RecvTimeoutError::Timeout) => continue,
            Err(RecvTimeoutError::Disconnected) => break,
        };
        let (from, p) = &mut publish[i];
        deliver(&ctx, from, p, sent_ns, &b);
    }
    drop(subs);
    Ok(())
}

/// Publishes one report on this host's bus (stamps shifted by the clock delta); false if it
/// could not be.
type Publish = Box<dyn FnMut(&[u8], i64) -> bool>;

/// The local publisher of one kind of report from host `from`; its history is offered to late
/// readers through `offers`.
fn publisher_of(
    bus: &Bus,
    report: Report,
    from: &str,
    offers: &mut Vec<Box<dyn Fn()>>,
) -> Result<Publish> {
    fn with_offer<T: Msg>(
        out: Sender<T>,
        offers: &mut Vec<Box<dyn Fn()>>,
    ) -> std::rc::Rc<Sender<T>> {
        let out = std::rc::Rc::new(out);
        let o = out.clone();
        offers.push(Box::new(move || o.offer_history()));
        out
    }
    Ok(match report {
        Report::Stage(st) => {
            let out = with_offer(bus.telemetry_sender(st)?, offers);
            Box::new(move |b, d| deliver_latest::<Telemetry>(&out, b, d))
        }
        Report::Actuator => {
            let out = with_offer(bus.actuator_telemetry_sender()?, offers);
            Box::new(move |b, d| deliver_latest::<ActuatorTelemetry>(&out, b, d))
        }
        Report::Bridge => {
            let out = with_offer(bus.bridge_telemetry_sender(from)?, offers);
            Box::new(move |b, d| deliver_latest::<BridgeTelemetry>(&out, b, d))
        }
        Report::Preview => {
            let out = with_offer(bus.preview_sender()?, offers);
            Box::new(move |b, d| deliver_latest::<PreviewMsg>(&out, b, d))
        }
        Report::Ticks => {
            let out = with_offer(bus.tick_sender()?, offers);
            Box::new(move |b, d| deliver_latest::<TickMsg>(&out, b, d))
        }
        Report::Events => {
            let out = with_offer(bus.host_event_sender(from)?, offers);
            // A restarted sending bridge replays its host's last 16 events (the log's
            // history), and every bridge repeats them for late joiners: deliver each
            // event once, by its log (boot, supervisor run) and index - not by its stamp,
            // which starts again near 0 on a rebooted host.
            let mut seen = EventDedup::default();
            Box::new(move |b, d| match from_bytes::<EventMsg>(b) {
                Some(e) if !seen.fresh(&e) => true,
                Some(_) => deliver_latest::<EventMsg>(&out, b, d),
                None => false,
            })
        }
    })
}

/// One report through the clock translation: reports are newest-only or repeated, so one
/// "from the future" (a clock step) is dropped rather than mistranslated, and the clock
/// checked now.
fn deliver(ctx: &Ctx, from: &str, p: &mut Publish, sent_ns: u64, b: &[u8]) {
    match ctx.clocks.delta_for(from, &ctx.view) {
        Some(d) => match Clocks::judge(sent_ns, d, x2c_shared::time::monotonic_ns()) {
            Fit::Fits => {
                p(b, d);
            }
            Fit::Late => {
                ctx.clocks.want();
                p(b, d);
            }
            Fit::Future => {
                ctx.clocks.want();
                add(&ctx.stats.unsynced, 1);
            }
        },
        None => add(&ctx.stats.unsynced, 1),
    }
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
