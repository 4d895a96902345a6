//! `x2c estop [--reset]`: the actuator's e-stop from any host of the set. On the actuator's
//! host it is a control request on the local bus; from another host it goes to this host's
//! bridge (its own queue: never behind a calibrate or a swap), which forwards it and hands
//! back the actuator's own answer. Anything short of that answer is reported as "NOT
//! delivered", at once when this host's bridge does not take it within 500 ms. A reset is
//! only taken on the actuator's host, where a person can see the robot.

use std::io::Write;
use std::path::Path;
use std::time::{Duration, Instant};

use anyhow::{bail, Result};
use x2c_shared::bus::Bus;
use x2c_shared::config::PipelineConfig;
use x2c_shared::msg::{ControlKind, ControlRequest, Stage};
use x2c_shared::time::CONTROL_REQUEST_TIMEOUT;

/// `x2c estop`'s flags.
#[derive(Debug, clap::Args)]
pub struct EstopArgs {
    /// The pipeline config (with `[hosts]` on a multi-host set).
    #[arg(long)]
    pub config: std::path::PathBuf,
    /// On a multi-host set: the host this machine is.
    #[arg(long)]
    pub host: Option<String>,
    /// Clear a latched e-stop instead.
    #[arg(long)]
    pub reset: bool,
}

/// `x2c estop`.
pub fn cli(a: EstopArgs) -> Result<()> {
    run(&a.config, a.host.as_deref(), a.reset)
}

/// Latches (or with `reset` clears) the actuator's e-stop and waits for its answer.
pub fn run(config: &Path, host: Option<&str>, reset: bool) -> Result<()> {
    let cfg = PipelineConfig::load_on(config, host)?;
    let what = if reset { "reset" } else { "e-stop" };
    let kind = if reset {
        ControlKind::Reset
    } else {
        ControlKind::EStop
    };
    let there = cfg.host_of(Stage::Actuate);
    let req = ControlRequest::new(kind, 0, 0).on_host(there);
    let started = Instant::now();
    let answer = if there == host {
        let bus = Bus::open_on(
            &cfg.pipeline.name,
            host,
            "x2c-estop",
            cfg.pipeline.mode,
            Duration::from_millis(cfg.pipeline.block_timeout_ms),
        )?;
        bus.control_request(Stage::Actuate, req, CONTROL_REQUEST_TIMEOUT)
            .map_err(anyhow::Error::from)
            .and_then(|r| {
                r.ok_or_else(|| {
                    anyhow::anyhow!(
                        "the actuator did not answer within {} s",
                        CONTROL_REQUEST_TIMEOUT.as_secs()
                    )
                })
            })
    } else {
        crate::relay::control(&cfg, host.unwrap_or_default(), Stage::Actuate, req)
    };
    let ms = started.elapsed().as_secs_f64() * 1e3;
    let on = there.map(|h| format!(" on host {h}")).unwrap_or_default();
    match answer {
        Ok(r) if r.ok == 1 => {
            writeln!(std::io::stdout().lock(), "{what} accepted by the actuator (pid {}){on} in {ms:.1} ms", r.pid)?;
            Ok(())
        }
        Ok(r) => bail!("the actuator (pid {}){on} refused the {what}", r.pid),
        Err(e) if reset => bail!("reset not delivered: {e:#}"),
        Err(e) => bail!(
            "e-stop NOT delivered: {e:#} - THE E-STOP IS NOT LATCHED; use the robot host's own e-stop (`x2c-actuate --config C --estop` there) or cut the robot's power"
        ),
    }
}
