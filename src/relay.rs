//! Requests for a stage on another host of the set, handed to this host's bridge over the bus
//! (`x2c_shared::bus::Bus::relay_request`): the bridge forwards them on its authenticated
//! session, so the `x2c` command opens no network session of its own (and links no Zenoh).

use std::time::Duration;

use anyhow::{bail, Result};
use x2c_shared::bus::{Bus, RelayKind, RelayOutcome};
use x2c_shared::config::PipelineConfig;
use x2c_shared::msg::{
    read_fixed_str, ControlKind, ControlRequest, ControlResponse, RelayControl, RelayControlAnswer,
    RelaySwap, RelaySwapAnswer, Stage, SwapRequest, SwapResponse,
};

/// How long this host's bridge has to take a request: past it, nothing was sent anywhere.
pub const TAKE_TIMEOUT: Duration = Duration::from_millis(500);
/// How long the far end has to answer a relayed control request, once the bridge has it: the
/// stage's own limit, the bridge's second on top (`bridge/src/requests.rs`) and one more.
pub const CONTROL_ANSWER_TIMEOUT: Duration =
    x2c_shared::time::CONTROL_REQUEST_TIMEOUT.saturating_add(Duration::from_secs(2));
/// ... and a relayed swap (the supervisor's own limit is below it).
pub const SWAP_ANSWER_TIMEOUT: Duration = x2c_shared::time::SWAP_REQUEST_TIMEOUT;

fn bus_of(cfg: &PipelineConfig, here: &str, what: &str) -> Result<Bus> {
    Ok(Bus::open_on(
        &cfg.pipeline.name,
        Some(here),
        what,
        cfg.pipeline.mode,
        Duration::from_millis(cfg.pipeline.block_timeout_ms),
    )?)
}

/// A control request for `stage` (on another host than `here`) through this host's bridge:
/// the stage's own response, or why there is none. E-stops go on their own queue.
pub fn control(
    cfg: &PipelineConfig,
    here: &str,
    stage: Stage,
    req: ControlRequest,
) -> Result<ControlResponse> {
    let Some(there) = cfg.host_of(stage) else {
        bail!("the set's config places no {}", stage.as_str());
    };
    if req.kind == ControlKind::Reset as u32 {
        bail!("{}", x2c_shared::hosts::reset_refusal(there));
    }
    let kind = if req.kind == ControlKind::EStop as u32 {
        RelayKind::EStop
    } else {
        RelayKind::Control
    };
    let bus = bus_of(cfg, here, "x2c-relay")?;
    let relayed = RelayControl {
        id: x2c_shared::bus::relay_id(),
        stage: stage as u32,
        _reserved: 0,
        req: req.on_host(Some(there)),
    };
    match bus.relay_request::<RelayControl, RelayControlAnswer>(
        kind,
        relayed,
        TAKE_TIMEOUT,
        CONTROL_ANSWER_TIMEOUT,
    )? {
        RelayOutcome::NotTaken => bail!(
            "this host's bridge ({here}) did not take the request within {} ms (is `x2c up --host {here}` running?)",
            TAKE_TIMEOUT.as_millis()
        ),
        RelayOutcome::NoAnswer => bail!(
            "no answer from host {there} within {} s",
            CONTROL_ANSWER_TIMEOUT.as_secs()
        ),
        RelayOutcome::Done(a) if a.delivered == 1 => Ok(a.resp),
        RelayOutcome::Done(a) => bail!("host {there}: {}", read_fixed_str(&a.message)),
    }
}

/// A swap request for a stage on another host, through this host's bridge.
pub fn swap(cfg: &PipelineConfig, here: &str, req: SwapRequest) -> Result<SwapResponse> {
    let bus = bus_of(cfg, here, "x2c-relay-swap")?;
    let relayed = RelaySwap {
        id: x2c_shared::bus::relay_id(),
        req,
    };
    match bus.relay_request::<RelaySwap, RelaySwapAnswer>(
        RelayKind::Swap,
        relayed,
        TAKE_TIMEOUT,
        SWAP_ANSWER_TIMEOUT,
    )? {
        RelayOutcome::NotTaken => bail!(
            "this host's bridge ({here}) did not take the swap request within {} ms (is `x2c up --host {here}` running?)",
            TAKE_TIMEOUT.as_millis()
        ),
        RelayOutcome::NoAnswer => bail!("no answer from the stage's host within {} s", SWAP_ANSWER_TIMEOUT.as_secs()),
        RelayOutcome::Done(a) if a.delivered == 1 => Ok(a.resp),
        RelayOutcome::Done(a) => bail!("{}", read_fixed_str(&a.resp.message)),
    }
}
