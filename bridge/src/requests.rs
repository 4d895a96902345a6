//! Requests across hosts, both ways.
//!
//! Out (this host's commands to another host's stages): a command (`x2c estop`, `x2c swap
//! --set`, the monitor's keys) hands its request to this bridge over the bus
//! (`x2c_shared::bus::RelayServer`); a relay thread per kind forwards it as a Zenoh query on
//! this bridge's own session and hands the far end's answer back. Queries go out without
//! waiting for each other (up to [`FORWARDED`] at once per kind), and e-stops have their own
//! service and thread, so an e-stop never waits behind a calibrate or a swap.
//!
//! In (other hosts' requests for this host's stages): queryables `@<host>/control/<stage>`
//! and `@<host>/control/supervisor`. Their callbacks never wait: they sort each request into
//! its own bounded queue (e-stops; the rest; swaps), each served by a thread that asks the
//! local stage or supervisor over iceoryx2 and replies with its answer. A reset is never
//! taken from another host: it is refused where it arrives, naming this host, because a reset
//! sets a robot moving again and only a person beside it may decide that.

use std::time::{Duration, Instant};

use anyhow::Result;
use crossbeam_channel::{bounded, Receiver as Chan};
use x2c_shared::bus::{Bus, RelayKind, RelayServer};
use x2c_shared::hosts::reset_refusal;
use x2c_shared::msg::{
    as_bytes, from_bytes, ControlKind, ControlRequest, ControlResponse, RelayAnswer, RelayControl,
    RelayControlAnswer, RelayRequest, RelaySwap, RelaySwapAnswer, Stage, SwapRequest, SwapResponse,
    RELAY_DONE,
};
use zenoh::query::{ConsolidationMode, Query, QueryTarget, Reply};
use zenoh::Wait;

use crate::streams::{zerr, Ctx};

/// How long a relayed control request may take at the stage: as long as one on its own host.
pub const CONTROL_TIMEOUT: Duration = x2c_shared::time::CONTROL_REQUEST_TIMEOUT;
/// How long a swap may take, end to end: as long as one on its own host.
pub const SWAP_TIMEOUT: Duration = x2c_shared::time::SWAP_REQUEST_TIMEOUT;
/// Queries in flight per relay kind; more are answered "busy" at once.
pub const FORWARDED: usize = 16;
/// Requests queued per kind on the receiving side; more are answered "busy" at once.
const QUEUED: usize = 16;

/// Control kinds another host may ask of a stage here: the e-stop, calibrate and ping. A
/// swap's drain, resume and handover stay inside the stage's host; stop is the supervisor's;
/// reset is a person's at the robot.
fn remote_may(kind: u32) -> bool {
    [
        ControlKind::EStop,
        ControlKind::Calibrate,
        ControlKind::Ping,
    ]
    .iter()
    .any(|k| *k as u32 == kind)
}

// ---------------------------------------------------------------------------------------
// Out: this host's requests for other hosts

/// Where a request goes: the Zenoh key and the payload, or why it goes nowhere.
type Route<'a, Req> = Box<dyn Fn(&Req) -> Result<(String, Vec<u8>), String> + 'a>;

/// A forwarded request: its ticket, the channel its reply comes on, its deadline, its key.
type InFlight<Req, Ans> = (
    x2c_shared::bus::RelayTicket<Req, Ans>,
    zenoh::handlers::FifoChannelHandler<Reply>,
    Instant,
    String,
);

/// Answers every forwarded request whose reply came, whose deadline passed or whose peer
/// went away; the others stay in flight.
fn finish_answered<Req, Ans>(
    server: &RelayServer<Req, Ans>,
    in_flight: &mut Vec<InFlight<Req, Ans>>,
    timeout: Duration,
    answer: &impl Fn(Result<Vec<u8>, String>) -> Ans,
) where
    Req: iceoryx2::prelude::ZeroCopySend + std::fmt::Debug + Copy + RelayRequest + 'static,
    Ans: iceoryx2::prelude::ZeroCopySend + std::fmt::Debug + Copy + RelayAnswer + 'static,
{
    let mut i = 0;
    while i < in_flight.len() {
        let (_, replies, deadline, key) = &in_flight[i];
        let done = match replies.try_recv() {
            Ok(Some(reply)) => Some(match reply.result() {
                Ok(sample) => Ok(sample.payload().to_bytes().into_owned()),
                Err(e) => Err(String::from_utf8_lossy(&e.payload().to_bytes()).into_owned()),
            }),
            Ok(None) if Instant::now() > *deadline => {
                Some(Err(format!("no answer on {key} within {timeout:?}")))
            }
            Ok(None) => None,
            Err(_) => Some(Err(format!(
                "no answer on {key}: the other host's bridge is not connected"
            ))),
        };
        match done {
            Some(r) => {
                let (t, ..) = in_flight.swap_remove(i);
                server.finish(t, answer(r));
            }
            None => i += 1,
        }
    }
}

/// Serves one relay service until the bridge stops (see the module docs).
fn relay<Req, Ans>(
    ctx: &Ctx,
    kind: RelayKind,
    timeout: Duration,
    route: Route<'_, Req>,
    answer: impl Fn(Result<Vec<u8>, String>) -> Ans,
) -> Result<()>
where
    Req: iceoryx2::prelude::ZeroCopySend + std::fmt::Debug + Copy + RelayRequest + 'static,
    Ans: iceoryx2::prelude::ZeroCopySend + std::fmt::Debug + Copy + RelayAnswer + 'static,
{
    let bus = ctx.bus(&format!("relay-{}", kind.as_str()))?;
    let server: RelayServer<Req, Ans> = bus.relay_server(kind)?;
    ctx.stop.on_stop(Box::new(server.waker()));
    let mut in_flight: Vec<InFlight<Req, Ans>> = Vec::new();
    let mut take_failures = x2c_shared::ratelimit::Every::new(Duration::from_secs(5));
    while !ctx.stopped() {
        loop {
            let t = match server.take() {
                Ok(Some(t)) => t,
                Ok(None) => break,
                // A command that went away mid-request, say: not the relay's end.
                Err(e) => {
                    if let Some(held) = take_failures.allow() {
                        tracing::warn!(
                            relay = kind.as_str(),
                            error = %e,
                            held_back = (held > 0).then_some(held),
                            "taking a relay request failed"
                        );
                    }
                    break;
                }
            };
            if in_flight.len() >= FORWARDED {
                server.finish(
                    t,
                    Ans::not_delivered(&format!(
                        "busy: {FORWARDED} {} requests already in flight",
                        kind.as_str()
                    )),
                );
                continue;
            }
            let (key, payload) = match route(t.request()) {
                Ok(r) => r,
                Err(why) => {
                    server.finish(t, Ans::not_delivered(&why));
                    continue;
                }
            };
            let sent = ctx
                .session
                .get(key.clone())
                .payload(payload)
                .consolidation(ConsolidationMode::None)
                .target(QueryTarget::All)
                .timeout(timeout)
                .wait();
            match sent {
                Ok(replies) => in_flight.push((t, replies, Instant::now() + timeout, key)),
                Err(e) => server.finish(t, Ans::not_delivered(&format!("zenoh: {e}"))),
            }
        }
        finish_answered(&server, &mut in_flight, timeout, &answer);
        // A command rings the relay's doorbell (a Unix datagram socket,
        // `x2c_shared::bus::relay`) with its request and with each resend every 10 ms until
        // this thread has it, so an idle relay sleeps until rung. (It used to look every 5 ms
        // for e-stops, from when the doorbell was an iceoryx2 notifier that a command's fresh
        // port often failed to ring: 200 wake-ups a second.) Answers in flight arrive on Zenoh
        // channels this loop cannot sleep on: looked at every 2 ms.
        server.wait(if !in_flight.is_empty() {
            Duration::from_millis(2)
        } else {
            crate::streams::STOP_FALLBACK
        });
    }
    Ok(())
}

/// E-stops (`kind` EStop) or the other control requests (`kind` Control) of this host's
/// commands, for stages of other hosts.
pub fn relay_control(ctx: &Ctx, kind: RelayKind) -> Result<()> {
    let plan = &ctx.plan;
    let route: Route<'_, RelayControl> = Box::new(move |r: &RelayControl| {
        let stage = Stage::from_index(r.stage).ok_or("no such stage")?;
        let there = plan
            .host_of(stage)
            .ok_or("the config places no such stage")?;
        if there == plan.host {
            return Err(format!(
                "{} runs on this host: its control channel is this host's bus",
                stage.as_str()
            ));
        }
        if r.req.kind == ControlKind::Reset as u32 {
            return Err(reset_refusal(there));
        }
        let req = r.req.on_host(Some(there));
        Ok((
            plan.names().remote_control(there, stage),
            as_bytes(&req).to_vec(),
        ))
    });
    relay::<RelayControl, RelayControlAnswer>(
        ctx,
        kind,
        CONTROL_TIMEOUT + Duration::from_secs(1),
        route,
        |r| match r.map(|b| from_bytes::<ControlResponse>(&b)) {
            Ok(Some(resp)) => RelayControlAnswer {
                phase: RELAY_DONE,
                delivered: 1,
                resp,
                ..RelayControlAnswer::not_delivered("")
            },
            Ok(None) => RelayControlAnswer::not_delivered("a malformed control response"),
            Err(why) => RelayControlAnswer::not_delivered(&why),
        },
    )
}

/// Swap requests of this host's `x2c swap --set` for stages of other hosts.
pub fn relay_swap(ctx: &Ctx) -> Result<()> {
    let plan = &ctx.plan;
    let route: Route<'_, RelaySwap> = Box::new(move |r: &RelaySwap| {
        let r = &r.req;
        let stage = Stage::from_index(r.stage).ok_or("no such stage")?;
        let there = plan
            .host_of(stage)
            .ok_or("the config places no such stage")?;
        if there == plan.host {
            return Err("that stage runs on this host: its supervisor is this host's".into());
        }
        Ok((plan.names().remote_supervisor(there), as_bytes(r).to_vec()))
    });
    relay::<RelaySwap, RelaySwapAnswer>(ctx, RelayKind::Swap, SWAP_TIMEOUT, route, |r| {
        match r.map(|b| from_bytes::<SwapResponse>(&b)) {
            Ok(Some(resp)) => RelaySwapAnswer {
                phase: RELAY_DONE,
                delivered: 1,
                resp,
            },
            Ok(None) => RelaySwapAnswer::not_delivered("a malformed swap response"),
            Err(why) => RelaySwapAnswer::not_delivered(&why),
        }
    })
}

// ---------------------------------------------------------------------------------------
// In: other hosts' requests for this host

/// The queryables and their queues; dropping it undeclares them.
pub struct Incoming {
    _queryables: Vec<zenoh::query::Queryable<()>>,
    pub estops: Chan<(Stage, Query)>,
    pub controls: Chan<(Stage, Query)>,
    pub swaps: Chan<Query>,
}

fn busy(q: Query, what: &str) {
    let _ = q
        .reply_err(format!("busy: {QUEUED} {what} requests are queued"))
        .wait();
}

/// Declares this host's queryables (see the module docs).
pub fn incoming(ctx: &Ctx) -> Result<Incoming> {
    let plan = &ctx.plan;
    let (estop_tx, estops) = bounded::<(Stage, Query)>(QUEUED);
    let (control_tx, controls) = bounded::<(Stage, Query)>(QUEUED);
    let (swap_tx, swaps) = bounded::<Query>(4);
    let mut queryables = Vec::new();
    for st in plan.stages_here() {
        let (estop_tx, control_tx) = (estop_tx.clone(), control_tx.clone());
        let host = plan.host.clone();
        queryables.push(
            ctx.session
                .declare_queryable(plan.names().remote_control(&plan.host, st))
                .callback(move |q| {
                    let req = q
                        .payload()
                        .and_then(|p| from_bytes::<ControlRequest>(&p.to_bytes()));
                    match req {
                        None => {
                            let _ = q.reply_err("not a ControlRequest").wait();
                        }
                        Some(r) if r.kind == ControlKind::Reset as u32 => {
                            tracing::warn!(
                                stage = st.as_str(),
                                "refused a reset from another host"
                            );
                            let _ = q.reply_err(reset_refusal(&host)).wait();
                        }
                        Some(r) if !remote_may(r.kind) => {
                            let _ = q
                                .reply_err(format!(
                                    "control kind {} is not accepted from another host",
                                    r.kind
                                ))
                                .wait();
                        }
                        Some(r) if r.kind == ControlKind::EStop as u32 => {
                            if let Err(e) = estop_tx.try_send((st, q)) {
                                busy(e.into_inner().1, "e-stop");
                            }
                        }
                        Some(_) => {
                            if let Err(e) = control_tx.try_send((st, q)) {
                                busy(e.into_inner().1, "control");
                            }
                        }
                    }
                })
                .wait()
                .map_err(zerr)?,
        );
    }
    queryables.push(
        ctx.session
            .declare_queryable(plan.names().remote_supervisor(&plan.host))
            .callback(move |q| {
                if let Err(e) = swap_tx.try_send(q) {
                    let _ = e
                        .into_inner()
                        .reply_err("busy: another swap request is queued")
                        .wait();
                }
            })
            .wait()
            .map_err(zerr)?,
    );
    Ok(Incoming {
        _queryables: queryables,
        estops,
        controls,
        swaps,
    })
}

/// The next queued request, asleep until one comes or the bridge stops (then None).
fn next_queued<T>(queries: &Chan<T>, ctx: &Ctx) -> Option<T> {
    while !ctx.stopped() {
        crossbeam_channel::select! {
            recv(queries) -> q => return q.ok(),
            recv(ctx.stop.stopping) -> _ => {},
            default(crate::streams::STOP_FALLBACK) => {},
        }
    }
    None
}

/// Answers queued control requests by asking the local stage (one queue: e-stops, or the
/// rest), until the bridge stops.
pub fn serve_control(bus: &Bus, queries: &Chan<(Stage, Query)>, ctx: &Ctx) {
    // One client per stage, made on first use and kept: an e-stop pays no port set-up.
    let mut clients: Vec<(Stage, x2c_shared::bus::ControlClient)> = Vec::new();
    while let Some((stage, q)) = next_queued(queries, ctx) {
        let req = q
            .payload()
            .and_then(|p| from_bytes::<ControlRequest>(&p.to_bytes()));
        let at = match clients.iter().position(|(s, _)| *s == stage) {
            Some(at) => at,
            None => match bus.control_client(stage) {
                Ok(c) => {
                    clients.push((stage, c));
                    clients.len() - 1
                }
                Err(e) => {
                    let _ = q.reply_err(e.to_string()).wait();
                    continue;
                }
            },
        };
        let client = &clients[at].1;
        let sent = match req.map(|r| client.request(r, CONTROL_TIMEOUT)) {
            Some(Ok(Some(resp))) => q
                .reply(q.key_expr().clone(), as_bytes(&resp).to_vec())
                .wait(),
            Some(Ok(None)) => q
                .reply_err(format!(
                    "the {} stage did not answer within {CONTROL_TIMEOUT:?}",
                    stage.as_str()
                ))
                .wait(),
            Some(Err(e)) => q.reply_err(e.to_string()).wait(),
            None => q.reply_err("not a ControlRequest").wait(),
        };
        if let Err(e) = sent {
            tracing::warn!(error = %e, "answering a control request failed");
        }
    }
}

/// Answers queued swap requests with this host's supervisor's response, until the bridge
/// stops. A swap takes seconds: no Zenoh callback may wait that long, hence this thread.
pub fn serve_swaps(bus: &Bus, queries: &Chan<Query>, ctx: &Ctx) {
    while let Some(q) = next_queued(queries, ctx) {
        let req = q
            .payload()
            .and_then(|p| from_bytes::<SwapRequest>(&p.to_bytes()));
        let answer = match req {
            None => Err("not a SwapRequest".to_string()),
            Some(r) => match bus.swap_request(r, SWAP_TIMEOUT - Duration::from_secs(5)) {
                Ok(Some(resp)) => Ok(resp),
                Ok(None) => Err("no answer from this host's supervisor".to_string()),
                Err(e) => Err(e.to_string()),
            },
        };
        let sent = match answer {
            Ok(resp) => q
                .reply(q.key_expr().clone(), as_bytes(&resp).to_vec())
                .wait(),
            Err(e) => q.reply_err(e).wait(),
        };
        if let Err(e) = sent {
            tracing::warn!(error = %e, "answering a swap request failed");
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_the_e_stop_calibrate_and_ping_come_from_another_host() {
        for k in [
            ControlKind::EStop,
            ControlKind::Calibrate,
            ControlKind::Ping,
        ] {
            assert!(remote_may(k as u32), "{k:?}");
        }
        for k in [
            ControlKind::Reset,
            ControlKind::Stop,
            ControlKind::Drain,
            ControlKind::Resume,
            ControlKind::Handover,
        ] {
            assert!(!remote_may(k as u32), "{k:?}");
        }
        assert!(reset_refusal("robot").contains("host robot"));
    }
}
