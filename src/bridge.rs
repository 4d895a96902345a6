//! The supervisor's side of a host's bridge (`x2c-bridge`, multi-host sets only): started
//! before the stages, waited for like a stage, restarted with back-off within the same budget
//! as a stage (`[supervisor]`), stopped after the stages. A bridge that exits 78 (its config
//! is wrong) or past its budget ends supervision.

use std::path::{Path, PathBuf};
use std::sync::OnceLock;
use std::time::{Duration, Instant};

use anyhow::{bail, Result};
use crossbeam_channel::Receiver as Chan;
use x2c_shared::bus::{Bus, Receiver};
use x2c_shared::config::PipelineConfig;
use x2c_shared::msg::{BridgeTelemetry, StageState};

use crate::procs::{bin_dir, STOP_GRACE};
use crate::procs::{Bridge, Exit, Proc, Procs};

/// The bridge's executable.
pub const BINARY: &str = "x2c-bridge";
/// Tests: an offset (ns) passed to the bridge as `--clock-offset-ns`, so that it sees its
/// host's clock shifted (see `x2c_bridge::clock::ClockView`).
pub const CLOCK_OFFSET_ENV: &str = "X2C_TEST_BRIDGE_CLOCK_OFFSET_NS";
/// Tests: `STEP_NS@AFTER_MS`, passed as `--clock-step-ns`/`--clock-step-after-ms`: the
/// bridge's view of its clock jumps mid-run (a suspend, a VM pause).
pub const CLOCK_STEP_ENV: &str = "X2C_TEST_BRIDGE_CLOCK_STEP";

/// The bridge's executable, beside the command's; if it was not built (`make demo` builds a
/// one-host set only), an error that says how to build it.
pub fn require_binary() -> Result<PathBuf> {
    let bin = bin_dir()?.join(BINARY);
    if !bin.is_file() {
        bail!(
            "this set runs across hosts ([hosts]) and needs the bridge, {}, which is not built: \
             run `make build`, or `cargo build --release -p x2c-bridge` (`cargo build -p \
             x2c-bridge` beside a debug build)",
            bin.display()
        );
    }
    Ok(bin)
}

/// Why this host's bridge is down for good: supervision of the set ends with it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Ended {
    /// What happened, on one line.
    pub message: String,
    /// It exited 78 (its configuration cannot work): restarting would not help.
    pub permanent: bool,
}

pub struct Keeper {
    procs: Procs<Bridge>,
    proc: Option<Proc<Bridge>>,
    config_path: PathBuf,
    host: String,
    echo_stderr: bool,
    generation: u32,
    restart_at: Option<Instant>,
    crashes: Vec<Instant>,
    max_restarts: u32,
    restart_window: Duration,
    backoff: Duration,
    telemetry: Receiver<BridgeTelemetry>,
    /// Newest telemetry of the running bridge.
    pub latest: Option<BridgeTelemetry>,
    outcome: Option<Ended>,
}

impl Keeper {
    pub fn start(
        cfg: &PipelineConfig,
        config_path: &Path,
        host: &str,
        echo_stderr: bool,
        bus: &Bus,
    ) -> Result<Keeper> {
        require_binary()?;
        let mut k = Keeper {
            procs: Procs::new(),
            proc: None,
            config_path: config_path.to_path_buf(),
            host: host.to_string(),
            echo_stderr,
            generation: 0,
            restart_at: None,
            crashes: Vec::new(),
            max_restarts: cfg.supervisor.max_restarts,
            restart_window: Duration::from_secs_f64(cfg.supervisor.restart_window_s.max(0.0)),
            backoff: Duration::from_millis(cfg.supervisor.restart_backoff_ms),
            telemetry: bus.bridge_telemetry_receiver(host)?,
            latest: None,
            outcome: None,
        };
        k.spawn()?;
        Ok(k)
    }

    fn spawn(&mut self) -> Result<()> {
        let bin = bin_dir()?.join(BINARY);
        let mut args = vec![
            "--config".to_string(),
            self.config_path.display().to_string(),
            "--host".to_string(),
            self.host.clone(),
            "--generation".to_string(),
            self.generation.to_string(),
            "--supervisor-pid".to_string(),
            std::process::id().to_string(),
        ];
        // Tests only: play a machine whose clock reads differently (the bridge's view alone).
        if let Ok(ns) = std::env::var(CLOCK_OFFSET_ENV) {
            args.push(format!("--clock-offset-ns={ns}"));
        }
        if let Some((ns, ms)) = std::env::var(CLOCK_STEP_ENV)
            .ok()
            .as_deref()
            .and_then(|v| v.split_once('@'))
        {
            args.push(format!("--clock-step-ns={ns}"));
            args.push(format!("--clock-step-after-ms={ms}"));
        }
        let echo = self.echo_stderr;
        let host = self.host.clone();
        let generation = self.generation;
        let span: OnceLock<tracing::Span> = OnceLock::new();
        let on_line = Box::new(move |line: &str| {
            if !echo {
                return;
            }
            let span = span.get_or_init(|| {
                tracing::info_span!(parent: None, "process", stage = "bridge", host = %host, generation)
            });
            span.in_scope(|| x2c_shared::log::relay(line));
        });
        let p = self.procs.spawn(Bridge, &bin, &args, on_line)?;
        tracing::debug!(pid = p.pid, generation, "bridge started");
        self.proc = Some(p);
        self.latest = None;
        Ok(())
    }

    pub fn pid(&self) -> Option<u32> {
        self.proc.as_ref().map(|p| p.pid)
    }

    pub fn exits(&self) -> &Chan<Exit<Bridge>> {
        self.procs.exits()
    }

    fn absorb(&mut self) {
        while let Ok(Some(t)) = self.telemetry.try_recv() {
            if Some(t.pid) == self.pid() {
                self.latest = Some(t);
            }
        }
    }

    /// A bridge exit: schedule a restart, or end supervision.
    pub fn record(&mut self, e: Exit<Bridge>) {
        if Some(e.pid) != self.pid() {
            return; // one we stopped
        }
        self.proc = None;
        let why = if e.last_err.is_empty() {
            format!("{BINARY} (pid {}) {}", e.pid, e.how)
        } else {
            format!("{BINARY} (pid {}) {}: {}", e.pid, e.how, e.last_err)
        };
        if e.permanent() {
            self.outcome = Some(Ended {
                message: why,
                permanent: true,
            });
            return;
        }
        let now = Instant::now();
        self.crashes
            .retain(|t| now.duration_since(*t) < self.restart_window);
        self.crashes.push(now);
        if self.crashes.len() as u32 > self.max_restarts {
            self.outcome = Some(Ended {
                message: format!(
                    "{why}; not restarted ({} exits within {:?})",
                    self.crashes.len(),
                    self.restart_window
                ),
                permanent: false,
            });
            return;
        }
        tracing::warn!(
            process = %BINARY,
            pid = e.pid,
            exit = %e.how,
            last_error = (!e.last_err.is_empty()).then_some(e.last_err.as_str()),
            backoff_ms = self.backoff.as_millis() as u64,
            "the bridge exited; restarting it after a back-off"
        );
        self.restart_at = Some(now + self.backoff);
    }

    /// Restarts a bridge whose back-off is over; returns an event line when it did.
    pub fn step(&mut self, now: Instant) -> Option<String> {
        self.absorb();
        let at = self.restart_at?;
        if now < at {
            return None;
        }
        self.restart_at = None;
        self.generation += 1;
        match self.spawn() {
            Ok(()) => Some(format!(
                "restarted {BINARY} (generation {}, pid {})",
                self.generation,
                self.pid().unwrap_or(0)
            )),
            Err(e) => {
                self.outcome = Some(Ended {
                    message: format!("restarting {BINARY}: {e:#}"),
                    permanent: false,
                });
                None
            }
        }
    }

    pub fn outcome(&mut self) -> Option<Ended> {
        self.outcome.take()
    }

    /// Waits until the bridge has opened its Zenoh session and started its streams (its first
    /// telemetry), or fails with its own last error line.
    pub fn wait_ready(&mut self, timeout: Duration, signalled: fn() -> bool) -> Result<()> {
        let deadline = Instant::now() + timeout;
        let tick = crossbeam_channel::tick(Duration::from_millis(10));
        loop {
            self.absorb();
            if self
                .latest
                .is_some_and(|t| t.state != StageState::Starting as u32)
            {
                return Ok(());
            }
            let exits = self.procs.exits().clone();
            crossbeam_channel::select! {
                recv(exits) -> e => if let Ok(e) = e {
                    if Some(e.pid) == self.pid() {
                        if e.permanent() {
                            return Err(x2c_shared::exit::ConfigFault::new(e.message()).into());
                        }
                        bail!("{BINARY} {}: {}", e.how, e.last_err);
                    }
                },
                recv(tick) -> _ => {},
            }
            if Instant::now() > deadline {
                bail!("{BINARY} did not report ready within {timeout:?}");
            }
            if signalled() {
                bail!("interrupted while starting {BINARY}");
            }
        }
    }

    /// SIGTERM, then SIGKILL after the grace period.
    pub fn stop(&mut self) {
        self.restart_at = None;
        let Some(p) = self.proc.take() else { return };
        p.signal(libc::SIGTERM);
        let deadline = Instant::now() + STOP_GRACE;
        loop {
            let left = deadline.saturating_duration_since(Instant::now());
            match self.procs.exits().recv_timeout(left) {
                Ok(e) if e.pid == p.pid => return,
                Ok(_) => continue,
                Err(_) => break,
            }
        }
        tracing::warn!(
            process = %BINARY,
            pid = p.pid,
            grace_ms = STOP_GRACE.as_millis() as u64,
            "did not stop within its grace period; killing it"
        );
        p.signal(libc::SIGKILL);
        let _ = self.procs.exits().recv_timeout(Duration::from_secs(5));
    }
}
