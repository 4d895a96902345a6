//! Requests across hosts: a stage's control channel (e-stop, reset, calibrate) and the
//! supervisor's swap channel.
//!
//! Swap requests across hosts. `x2c swap` typed on one host for a stage that runs on another
//! asks that host's bridge (`x2c/<pipeline>/@<host>/control/supervisor`, a Zenoh queryable),
//! which hands the request to its own supervisor over iceoryx2 and answers with the
//! supervisor's response. The swap itself (make before break, drain, resume) runs on the
//! stage's host as it always does; a path in the request is read there.

use std::time::Duration;

use anyhow::{bail, Context, Result};
use x2c_shared::bus::Bus;
use x2c_shared::config::PipelineConfig;
use x2c_shared::msg::{as_bytes, from_bytes, SwapRequest, SwapResponse};
use zenoh::Wait;

/// How long a swap may take, end to end (the supervisor's own limit is below it).
pub const SWAP_TIMEOUT: Duration = Duration::from_secs(180);

pub fn key(pipeline: &str, host: &str) -> String {
    format!("x2c/{pipeline}/@{host}/control/supervisor")
}

/// The bridge's side: answers queries with this host's supervisor's response. Runs on its own
/// thread: a swap takes seconds, and no Zenoh callback may wait that long.
pub fn serve(
    bus: &Bus,
    queries: crossbeam_channel::Receiver<zenoh::query::Query>,
    stop: &dyn Fn() -> bool,
) {
    while !stop() {
        let Ok(q) = queries.recv_timeout(Duration::from_millis(100)) else {
            continue;
        };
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
            tracing::warn!("answering a swap request: {e}");
        }
    }
}

/// The client's side (`x2c swap --set C --host H`): a Zenoh client of `stage_host`'s bridge,
/// with `from_host`'s identity (its TLS certificate) when the set runs over TLS.
pub fn request(
    cfg: &PipelineConfig,
    from_host: &str,
    stage_host: &str,
    req: SwapRequest,
) -> Result<SwapResponse> {
    let b = ask(
        cfg,
        from_host,
        stage_host,
        key(&cfg.pipeline.name, stage_host),
        as_bytes(&req).to_vec(),
        SWAP_TIMEOUT,
    )?;
    from_bytes::<SwapResponse>(&b).context("a malformed swap response")
}

/// A stage's control channel on another host: `x2c/<pipeline>/@<host>/control/<stage>`.
pub fn control_key(pipeline: &str, host: &str, stage: x2c_shared::msg::Stage) -> String {
    format!("x2c/{pipeline}/@{host}/control/{}", stage.as_str())
}

/// How long a relayed control request may take: the stage answers between messages.
pub const CONTROL_TIMEOUT: Duration = Duration::from_secs(3);

/// The bridge's side of relayed control requests: asks the local stage, answers with its
/// response (an error reply when it did not answer: the caller reports "not delivered").
pub fn serve_control(
    bus: &Bus,
    queries: crossbeam_channel::Receiver<(x2c_shared::msg::Stage, zenoh::query::Query)>,
    stop: &dyn Fn() -> bool,
) {
    use x2c_shared::msg::ControlRequest;
    while !stop() {
        let Ok((stage, q)) = queries.recv_timeout(Duration::from_millis(100)) else {
            continue;
        };
        let req = q
            .payload()
            .and_then(|p| from_bytes::<ControlRequest>(&p.to_bytes()));
        let sent = match req.map(|r| bus.control_request(stage, r, CONTROL_TIMEOUT)) {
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
            tracing::warn!("answering a control request: {e}");
        }
    }
}

/// One query to another host's bridge, with this host's identity; the reply's bytes.
fn ask(
    cfg: &PipelineConfig,
    from_host: &str,
    to_host: &str,
    key: String,
    payload: Vec<u8>,
    timeout: Duration,
) -> Result<Vec<u8>> {
    let ep = cfg
        .reach_of(to_host)
        .with_context(|| format!("host {to_host}: no endpoint"))?;
    let mut z = crate::zenoh_config(cfg, from_host)?;
    let set = crate::set;
    set(&mut z, "mode", "client".into())?;
    set(&mut z, "listen/endpoints", serde_json::json!([]))?;
    set(
        &mut z,
        "connect/endpoints",
        serde_json::json!([ep.to_string()]),
    )?;
    set(
        &mut z,
        "connect/timeout_ms",
        serde_json::json!(timeout.as_millis() as u64),
    )?;
    let session = zenoh::open(z)
        .wait()
        .map_err(|e| anyhow::anyhow!("connecting to host {to_host} ({ep}): {e}"))?;
    let replies = session
        .get(key)
        .payload(payload)
        .timeout(timeout)
        .wait()
        .map_err(|e| anyhow::anyhow!("asking host {to_host}: {e}"))?;
    let reply = replies.recv_timeout(timeout + Duration::from_secs(1));
    let _ = session.close().wait();
    let reply = reply
        .map_err(|e| anyhow::anyhow!("no answer from host {to_host}: {e}"))?
        .with_context(|| format!("no answer from host {to_host}'s bridge within {timeout:?}"))?;
    match reply.result() {
        Ok(sample) => Ok(sample.payload().to_bytes().into_owned()),
        Err(e) => bail!(
            "host {to_host}: {}",
            String::from_utf8_lossy(&e.payload().to_bytes())
        ),
    }
}

/// A control request to a stage on another host, acknowledged end to end: `Ok` carries the
/// stage's own response; any failure (no session, no bridge, the stage silent) is an error,
/// so the caller can say the request was not delivered.
pub fn control_request(
    cfg: &PipelineConfig,
    from_host: &str,
    stage: x2c_shared::msg::Stage,
    req: x2c_shared::msg::ControlRequest,
) -> Result<x2c_shared::msg::ControlResponse> {
    let to = cfg
        .host_of(stage)
        .context("the set's config places no stage")?;
    let req = req.on_host(Some(to));
    let b = ask(
        cfg,
        from_host,
        to,
        control_key(&cfg.pipeline.name, to, stage),
        as_bytes(&req).to_vec(),
        CONTROL_TIMEOUT + Duration::from_secs(2),
    )?;
    from_bytes(&b).context("a malformed control response")
}
