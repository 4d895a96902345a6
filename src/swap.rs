//! `x2c swap <stage>`: replace a running stage without stopping the robot.
//!
//! Make before break, for the frame-consuming stages (warp, regress):
//! 1. the supervisor starts the replacement with `--standby`: it loads its model, warms up,
//!    subscribes to its input and reports ready, then holds the first frame that reaches it
//!    without working on it (telemetry `first_seq`);
//! 2. the handover point F is that frame's seq (or, if no frame arrives, the old process's
//!    last seq + 1): the old process is told `Drain(F)` - it finishes every frame before F in
//!    its queue, skips the rest and exits;
//! 3. as soon as the old one has handled its last frame (not when it has exited) the
//!    replacement gets `Resume(first)` and works from `first` on: F, or the old process's
//!    last + 1 if it had already gone past F (the replacement skips what it held before).
//!
//! Every frame before F reached the old process (the replacement was not subscribed yet, or
//! the old one got it too) and every frame from F on reaches the replacement (it subscribed
//! before F was published), so in lossless mode nothing is lost; consumers drop a frame id
//! they have already seen, so nothing is duplicated. If the replacement fails to start or is
//! not ready in time it is stopped and the old process keeps running; the error says why.
//! Capture is swapped break-before-make (a camera cannot be opened twice).
//!
//! Actuate ([`handover`]): the replacement starts in standby - subscribed to the control
//! vectors, the robot link and the state file left alone (the old actuator holds both locks).
//! The old actuator is told `Handover`: at its next tick boundary it stops ticking (no stop
//! sequence: the robot stays where it is), its last command already in the state file,
//! closes the link and exits. The replacement gets `Resume(first seq it owns)`, opens the
//! state file and the link and continues from that command through its own envelope (easing
//! into its profile's limits if they are narrower), so the command stream has no step beyond
//! the velocity limit. The robot sees no frames for the few ticks of the handover; the robot-
//! side watchdog (docs/protocol.md) holds it.

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use x2c_shared::bus::Bus;
use x2c_shared::config::PipelineConfig;
use x2c_shared::msg::{
    fixed_str, read_fixed_str, ControlKind, ControlRequest, Stage, StageState, SwapKind,
    SwapRequest, SwapResponse,
};

use crate::cleanup;
use crate::supervisor::{ready_timeout, Supervisor};

/// How long the old process may take to finish its queue after `Drain`.
pub const DRAIN_TIMEOUT: Duration = Duration::from_secs(10);
/// How long to wait for the replacement's first frame before handing over at the old
/// process's last frame instead (an idle pipeline).
pub const FIRST_FRAME_WAIT: Duration = Duration::from_secs(2);

pub fn refuse(req: &SwapRequest, why: &str) -> SwapResponse {
    let _ = req;
    SwapResponse {
        ok: 0,
        old_pid: 0,
        new_pid: 0,
        generation: 0,
        handover_seq: 0,
        message: fixed_str(why),
    }
}

/// Serves one swap request inside the supervisor.
pub fn handle(sup: &mut Supervisor, req: &SwapRequest) -> SwapResponse {
    match swap(sup, req) {
        Ok(r) => r,
        Err(e) => {
            let msg = format!("{e:#}");
            sup.event(format!("swap refused: {msg}"));
            refuse(req, &msg)
        }
    }
}

/// Writes `base` with `regress.model` replaced (absolute), next to the pipeline's runtime files.
fn config_with_model(sup: &Supervisor, model: &Path, generation: u32) -> Result<PathBuf> {
    let base = &sup.stage_configs[Stage::Regress.index()];
    let text =
        std::fs::read_to_string(base).with_context(|| format!("reading {}", base.display()))?;
    let mut doc: toml::Table = text
        .parse()
        .with_context(|| format!("parsing {}", base.display()))?;
    let regress = doc
        .get_mut("regress")
        .and_then(|v| v.as_table_mut())
        .context("config has no [regress]")?;
    regress.insert(
        "model".into(),
        toml::Value::String(model.display().to_string()),
    );
    // Keep relative paths of the base config meaningful: resolve them against its directory.
    let base_dir = base.parent().map(Path::to_path_buf).unwrap_or_default();
    for (section, key) in [("capture", "folder"), ("actuate", "log")] {
        if let Some(v) = doc
            .get_mut(section)
            .and_then(|t| t.as_table_mut())
            .and_then(|t| t.get_mut(key))
        {
            if let Some(p) = v.as_str().map(PathBuf::from).filter(|p| p.is_relative()) {
                *v = toml::Value::String(base_dir.join(p).display().to_string());
            }
        }
    }
    let out = sup
        .config
        .runtime_dir()
        .join(format!("regress.gen{generation}.toml"));
    std::fs::write(&out, toml::to_string(&doc)?)
        .with_context(|| format!("writing {}", out.display()))?;
    Ok(out)
}

fn swap(sup: &mut Supervisor, req: &SwapRequest) -> Result<SwapResponse> {
    let stage = Stage::from_index(req.stage).context("unknown stage")?;
    let path = PathBuf::from(read_fixed_str(&req.path));
    let generation = sup.generations[stage.index()] + 1;
    let config = match req.kind {
        k if k == SwapKind::Model as u32 => {
            if stage != Stage::Regress {
                bail!(
                    "--model swaps only regress; use --config for {}",
                    stage.as_str()
                );
            }
            config_with_model(sup, &path, generation)?
        }
        k if k == SwapKind::Config as u32 => path,
        k => bail!("unknown swap kind {k}"),
    };
    let new_cfg = PipelineConfig::load(&config)?;
    if new_cfg.pipeline.name != sup.config.pipeline.name
        || new_cfg.pipeline.mode != sup.config.pipeline.mode
    {
        bail!(
            "a swap cannot change `pipeline.name` or `pipeline.mode` ({})",
            config.display()
        );
    }
    let old_pid = sup.pid(stage).context("the stage is not running")?;
    match stage {
        Stage::Warp | Stage::Regress => make_before_break(sup, stage, &config, generation, old_pid),
        Stage::Capture => break_before_make(sup, stage, &config, generation, old_pid),
        Stage::Actuate => handover(sup, config.as_path(), generation, old_pid),
    }
}

fn control(sup: &Supervisor, stage: Stage, kind: ControlKind, pid: u32, arg: u64) -> Result<bool> {
    let r = sup.bus().control_request(
        stage,
        ControlRequest::new(kind, pid, arg),
        Duration::from_secs(2),
    )?;
    Ok(r.is_some_and(|r| r.ok == 1))
}

fn make_before_break(
    sup: &mut Supervisor,
    stage: Stage,
    config: &Path,
    generation: u32,
    old_pid: u32,
) -> Result<SwapResponse> {
    let new_pid = sup.spawn_standby(stage, config, generation)?;
    if let Err(e) = sup.wait_ready(new_pid, ready_timeout(&sup.config)) {
        sup.kill_pid(new_pid);
        cleanup::reap_dead_nodes(&sup.config.pipeline.name);
        bail!(
            "replacement {} (pid {new_pid}) failed: {e:#}; pid {old_pid} keeps serving",
            stage.as_str()
        );
    }
    // The handover point.
    let start = Instant::now();
    let handover = loop {
        sup.poll_telemetry();
        if let Some(first) = sup
            .telemetry_of_pid(new_pid)
            .map(|t| t.first_seq)
            .filter(|&f| f != u64::MAX)
        {
            break first;
        }
        if start.elapsed() > FIRST_FRAME_WAIT {
            let old = sup.telemetry_of_pid(old_pid);
            break old
                .filter(|t| t.first_seq != u64::MAX)
                .map(|t| t.last_seq + 1)
                .unwrap_or(0);
        }
        std::thread::sleep(Duration::from_millis(5));
    };
    let drain = sup.bus().control_request(
        stage,
        ControlRequest::new(ControlKind::Drain, old_pid, handover),
        Duration::from_secs(2),
    )?;
    // Where the replacement starts: if the old process was already at or past F it handles
    // nothing more (it answered between frames and stops), so the replacement can start at
    // once after its last frame; otherwise wait until it has finished F - 1 (it publishes
    // telemetry the moment it does), not until it has exited - its teardown is not on the
    // control stream's critical path.
    let handled_any = sup
        .telemetry_of_pid(old_pid)
        .is_some_and(|t| t.first_seq != u64::MAX);
    let first = match drain.filter(|r| r.ok == 1) {
        Some(_) if handover == 0 => 0,
        Some(r) if handled_any && r.last_seq + 1 >= handover => r.last_seq + 1,
        Some(_) => {
            let start = Instant::now();
            loop {
                sup.poll_telemetry();
                let done = sup
                    .telemetry_of_pid(old_pid)
                    .is_some_and(|t| t.first_seq != u64::MAX && t.last_seq + 1 >= handover);
                if done || sup.wait_exit(old_pid, Duration::from_millis(1)) {
                    break handover;
                }
                if start.elapsed() > DRAIN_TIMEOUT {
                    tracing::warn!(
                        "{} pid {old_pid} did not finish within {DRAIN_TIMEOUT:?}; stopping it",
                        stage.as_str()
                    );
                    sup.kill_pid(old_pid);
                    break handover;
                }
            }
        }
        None => {
            tracing::warn!(
                "{} pid {old_pid} did not answer Drain; stopping it",
                stage.as_str()
            );
            sup.kill_pid(old_pid);
            handover
        }
    };
    if !control(sup, stage, ControlKind::Resume, new_pid, first)? {
        bail!(
            "replacement {} (pid {new_pid}) did not answer Resume",
            stage.as_str()
        );
    }
    if !sup.wait_exit(old_pid, DRAIN_TIMEOUT) {
        tracing::warn!(
            "{} pid {old_pid} did not exit within {DRAIN_TIMEOUT:?}; stopping it",
            stage.as_str()
        );
        sup.kill_pid(old_pid);
    }
    let msg = format!(
        "swapped {}: pid {old_pid} -> pid {new_pid} at frame {handover} (generation {generation})",
        stage.as_str()
    );
    Ok(record_swap(
        sup,
        stage,
        config,
        generation,
        (old_pid, new_pid),
        handover,
        msg,
    ))
}

/// How long the replacement actuator may take to open the state file and the link after
/// `Resume` before the swap counts as failed.
pub const TAKEOVER_TIMEOUT: Duration = Duration::from_secs(5);

fn handover(
    sup: &mut Supervisor,
    config: &Path,
    generation: u32,
    old_pid: u32,
) -> Result<SwapResponse> {
    let stage = Stage::Actuate;
    let new_pid = sup.spawn_standby(stage, config, generation)?;
    if let Err(e) = sup.wait_ready(new_pid, ready_timeout(&sup.config)) {
        sup.kill_pid(new_pid);
        cleanup::reap_dead_nodes(&sup.config.pipeline.name);
        bail!("replacement actuate (pid {new_pid}) failed: {e:#}; pid {old_pid} keeps driving the robot");
    }
    let answer = sup.bus().control_request(
        stage,
        ControlRequest::new(ControlKind::Handover, old_pid, 0),
        Duration::from_secs(2),
    )?;
    let Some(answer) = answer.filter(|r| r.ok == 1) else {
        sup.kill_pid(new_pid);
        cleanup::reap_dead_nodes(&sup.config.pipeline.name);
        bail!("actuate pid {old_pid} did not accept the handover; it keeps driving the robot");
    };
    if !sup.wait_exit(old_pid, DRAIN_TIMEOUT) {
        // It still holds the link: stop it (its state file is written every tick, so the
        // replacement still continues from its last command).
        tracing::warn!(
            "actuate pid {old_pid} did not hand over within {DRAIN_TIMEOUT:?}; stopping it"
        );
        sup.kill_pid(old_pid);
    }
    // The first vector the replacement owns: after the old one's last (its final telemetry,
    // else what it said when it accepted).
    sup.poll_telemetry();
    let first = match sup.telemetry_of_pid(old_pid) {
        Some(t) if t.frames_in > 0 => t.last_seq + 1,
        _ if answer.last_seq > 0 => answer.last_seq + 1,
        _ => 0,
    };
    let took_over = control(sup, stage, ControlKind::Resume, new_pid, first).and_then(|ok| {
        if !ok {
            bail!("it did not answer Resume");
        }
        // It says Running once the state file and the link are open.
        let start = Instant::now();
        loop {
            sup.poll_telemetry();
            if sup
                .telemetry_of_pid(new_pid)
                .is_some_and(|t| t.state == StageState::Running as u32)
            {
                return Ok(());
            }
            if sup.wait_exit(new_pid, Duration::from_millis(5)) {
                bail!("it exited while taking over");
            }
            if start.elapsed() > TAKEOVER_TIMEOUT {
                bail!("it did not take over within {TAKEOVER_TIMEOUT:?}");
            }
        }
    });
    if let Err(e) = took_over {
        // The old actuator is gone: bring it back (from the same state file) so the robot is
        // driven again, and report.
        sup.kill_pid(new_pid);
        cleanup::reap_dead_nodes(&sup.config.pipeline.name);
        let back = sup
            .spawn(stage)
            .and_then(|pid| sup.wait_ready(pid, ready_timeout(&sup.config)));
        bail!(
            "replacement actuate (pid {new_pid}) failed to take over: {e:#}; the previous \
             configuration was restarted ({})",
            if back.is_ok() { "ok" } else { "failed too" }
        );
    }
    let msg = format!(
        "swapped actuate: pid {old_pid} -> pid {new_pid} at control vector {first} (generation {generation})"
    );
    Ok(record_swap(
        sup,
        stage,
        config,
        generation,
        (old_pid, new_pid),
        first,
        msg,
    ))
}

/// A swap that succeeded: the supervisor records the new configuration (a later restart
/// brings back the new stage), logs the event and answers.
fn record_swap(
    sup: &mut Supervisor,
    stage: Stage,
    config: &Path,
    generation: u32,
    (old_pid, new_pid): (u32, u32),
    handover_seq: u64,
    msg: String,
) -> SwapResponse {
    sup.stage_configs[stage.index()] = config.to_path_buf();
    sup.generations[stage.index()] = generation;
    sup.event(msg.clone());
    SwapResponse {
        ok: 1,
        old_pid,
        new_pid,
        generation,
        handover_seq,
        message: fixed_str(&msg),
    }
}

fn break_before_make(
    sup: &mut Supervisor,
    stage: Stage,
    config: &Path,
    generation: u32,
    old_pid: u32,
) -> Result<SwapResponse> {
    // A camera cannot be opened by two processes: stop the old source, then start the new one.
    // Its stream id is new, so consumers start a new sequence.
    sup.kill_pid(old_pid);
    cleanup::reap_dead_nodes(&sup.config.pipeline.name);
    let previous = sup.stage_configs[stage.index()].clone();
    sup.stage_configs[stage.index()] = config.to_path_buf();
    sup.generations[stage.index()] = generation;
    let started = sup
        .spawn(stage)
        .and_then(|pid| sup.wait_ready(pid, ready_timeout(&sup.config)).map(|_| pid));
    match started {
        Ok(new_pid) => {
            let msg = format!(
                "swapped {} (break before make): pid {old_pid} -> pid {new_pid}",
                stage.as_str()
            );
            sup.event(msg.clone());
            Ok(SwapResponse {
                ok: 1,
                old_pid,
                new_pid,
                generation,
                handover_seq: 0,
                message: fixed_str(&msg),
            })
        }
        Err(e) => {
            // Bring the old source back.
            if let Some(pid) = sup.pid(stage) {
                sup.kill_pid(pid);
            }
            sup.stage_configs[stage.index()] = previous;
            let back = sup
                .spawn(stage)
                .and_then(|pid| sup.wait_ready(pid, ready_timeout(&sup.config)));
            bail!(
                "replacement {} failed: {e:#}; the previous one was restarted ({})",
                stage.as_str(),
                if back.is_ok() { "ok" } else { "failed too" }
            );
        }
    }
}

/// Client side: asks the running `x2c up` of `pipeline` to swap `stage`.
pub fn request(pipeline: &str, stage: Stage, kind: SwapKind, path: &Path) -> Result<SwapResponse> {
    let path = std::fs::canonicalize(path).unwrap_or_else(|_| path.to_path_buf());
    let p = path.display().to_string();
    if p.len() >= x2c_shared::msg::SWAP_PATH_LEN {
        bail!("path too long ({} bytes)", p.len());
    }
    let bus = Bus::open(
        pipeline,
        "x2c-swap",
        x2c_shared::config::DeliveryMode::Lossless,
        Duration::from_secs(1),
    )?;
    let req = SwapRequest {
        stage: stage as u32,
        kind: kind as u32,
        path: fixed_str(&p),
    };
    match bus.swap_request(req, Duration::from_secs(180))? {
        None => bail!("no answer from the supervisor of pipeline `{pipeline}` (is it up?)"),
        Some(r) if r.ok == 1 => Ok(r),
        Some(r) => bail!("swap refused: {}", read_fixed_str(&r.message)),
    }
}
