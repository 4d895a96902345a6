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
    let ep = cfg
        .reach_of(stage_host)
        .with_context(|| format!("host {stage_host}: no endpoint"))?;
    let mut z = crate::zenoh_config(cfg, from_host)?;
    let set = |z: &mut zenoh::Config, k: &str, v: serde_json::Value| {
        z.insert_json5(k, &v.to_string())
            .map_err(|e| anyhow::anyhow!("zenoh config {k}: {e}"))
    };
    set(&mut z, "mode", "client".into())?;
    set(&mut z, "listen/endpoints", serde_json::json!([]))?;
    set(
        &mut z,
        "connect/endpoints",
        serde_json::json!([ep.to_string()]),
    )?;
    let session = zenoh::open(z)
        .wait()
        .map_err(|e| anyhow::anyhow!("connecting to host {stage_host} ({ep}): {e}"))?;
    let replies = session
        .get(key(&cfg.pipeline.name, stage_host))
        .payload(as_bytes(&req).to_vec())
        .timeout(SWAP_TIMEOUT)
        .wait()
        .map_err(|e| anyhow::anyhow!("asking host {stage_host}: {e}"))?;
    let reply = replies
        .recv_timeout(SWAP_TIMEOUT)
        .map_err(|e| anyhow::anyhow!("no answer from host {stage_host}: {e}"))?
        .with_context(|| {
            format!("no answer from host {stage_host}'s bridge within {SWAP_TIMEOUT:?}")
        })?;
    let _ = session.close().wait();
    match reply.result() {
        Ok(sample) => from_bytes::<SwapResponse>(&sample.payload().to_bytes())
            .context("a malformed swap response"),
        Err(e) => bail!(
            "host {stage_host}: {}",
            String::from_utf8_lossy(&e.payload().to_bytes())
        ),
    }
}
