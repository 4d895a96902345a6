//! `x2c up`: starts the four stages as separate OS processes, watches them, restarts a stage
//! that dies (with back-off, within a budget), serves `x2c swap`, and stops them in order.
//!
//! The supervisor is one event loop ([`Supervisor::supervise`]) over crossbeam channels: child
//! exits (one waiter thread per child, [`crate::procs`]), signals (signal-hook, through a
//! channel), and a tick. The tick is there because the bus side has no wake-up for the
//! supervisor: stages publish telemetry (4 Hz) and clients send swap requests without notifying
//! an event, so both are read on each tick ([`TICK`]). Nothing sleeps to synchronise: a
//! restart's back-off, a ready deadline, a stop's grace period and every swap phase are
//! deadlines checked on the loop's wake-ups. Restarts and swaps are state (`Restart`,
//! [`crate::swap::Desk`]) that the loop advances, so a crash of one stage is handled while
//! another is being swapped.

use std::collections::{HashMap, VecDeque};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::OnceLock;
use std::time::{Duration, Instant};

use anyhow::{anyhow, bail, Context, Result};
use crossbeam_channel::{select, Receiver as Chan, Sender as ChanTx};
use x2c_shared::bus::{Bus, Receiver, Sender, SupervisorServer, SwapTicket};
use x2c_shared::config::PipelineConfig;
use x2c_shared::exit;
use x2c_shared::msg::{
    fixed_str, ControlKind, ControlRequest, ControlResponse, EventMsg, Stage, StageState, SwapKind,
    Telemetry,
};

use crate::cleanup;
pub use crate::procs::{bin_dir, ACTUATE_STOP_GRACE, STOP_GRACE};
use crate::procs::{Exit, Proc, Procs};
use crate::swap::{self, Desk, Plan, SwapOps, Timeouts};

/// How long a SIGKILLed child may take to be reaped.
const KILL_WAIT: Duration = Duration::from_secs(5);
/// How often the loop reads the bus (telemetry, swap requests), which has no wake-up for it.
pub const TICK: Duration = Duration::from_millis(10);
/// The same while a swap runs: in lossless mode the replacement's held frames back-pressure
/// the stage before it until `Resume`, so each phase change must be seen at once, not at the
/// next 10 ms tick (`x2c bench swap`: the largest gap per swap went from 1.11 to 2.0 frame
/// periods with the slow tick alone).
pub const SWAP_TICK: Duration = Duration::from_millis(1);

static SIGNALLED: AtomicBool = AtomicBool::new(false);

/// Wakes the event loop when SIGINT/SIGTERM arrives ([`SIGNALLED`] is the fact, this the
/// doorbell: a wake-up seen by one wait is not lost to the next, the flag stays set).
fn signal_channel() -> &'static (ChanTx<()>, Chan<()>) {
    static CHANNEL: OnceLock<(ChanTx<()>, Chan<()>)> = OnceLock::new();
    CHANNEL.get_or_init(|| crossbeam_channel::bounded(1))
}

/// SIGINT and SIGTERM stop the supervisor in order instead of killing it: signal-hook's
/// handler writes to a pipe, a thread turns that into [`signalled`] and a wake-up.
pub fn install_signal_handlers() {
    static INSTALLED: OnceLock<()> = OnceLock::new();
    INSTALLED.get_or_init(|| {
        let signals = signal_hook::iterator::Signals::new([
            signal_hook::consts::SIGINT,
            signal_hook::consts::SIGTERM,
        ]);
        let mut signals = match signals {
            Ok(s) => s,
            Err(e) => {
                tracing::warn!(error = %e, "installing the SIGINT/SIGTERM handlers failed");
                return;
            }
        };
        let spawned = std::thread::Builder::new()
            .name("signals".into())
            .spawn(move || {
                for _ in signals.forever() {
                    SIGNALLED.store(true, Ordering::SeqCst);
                    let _ = signal_channel().0.try_send(());
                }
            });
        if let Err(e) = spawned {
            tracing::warn!(error = %e, "starting the signal thread failed");
        }
    });
}

pub fn signalled() -> bool {
    SIGNALLED.load(Ordering::SeqCst)
}

/// The supervisor's pid file of `cfg`'s domain.
pub fn pid_file(cfg: &PipelineConfig) -> PathBuf {
    pid_file_of(&cfg.domain())
}

/// The supervisor's pid file of a shared-memory domain (`pipeline` or `pipeline@host`): the one
/// place its name is spelled (`x2c down` and `x2c status` read it).
pub fn pid_file_of(domain: &str) -> PathBuf {
    x2c_shared::config::runtime_dir(domain).join("supervisor.pid")
}

/// Why supervision ended.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Outcome {
    /// The caller's condition was met.
    Done,
    /// SIGINT/SIGTERM reached the supervisor (or `x2c down`).
    Signal,
    /// A stage exited and was not (or could no longer be) restarted.
    StageExited {
        stage: Stage,
        pid: u32,
        how: String,
        last_err: String,
        /// It (or its restart) exited 78: a permanent configuration error.
        permanent: bool,
        why_not_restarted: String,
    },
    /// This host's bridge exited and could not be restarted.
    BridgeExited { message: String, permanent: bool },
}

/// The processes, what they report and how they ended: everything a swap needs
/// ([`SwapOps`]), kept apart from the supervisor's policy (restarts, swaps, stopping).
struct Plant {
    procs: Procs,
    exits_rx: Chan<Exit>,
    /// Running children, oldest first (a swap briefly has two of one stage).
    live: Vec<Proc>,
    /// Exits seen and not yet consumed, by pid.
    exits: HashMap<u32, Exit>,
    /// Exits of children nobody was stopping, oldest first: crashes, or a swap's own.
    unexpected: VecDeque<Exit>,
    /// Newest telemetry per process (two processes of a stage publish during a swap).
    latest: HashMap<u32, Telemetry>,
    telemetry: Vec<Receiver<Telemetry>>,
    bus: Bus,
    /// The shared-memory domain (the pipeline, plus `@<host>` on a multi-host set).
    pipeline: String,
    /// This host's name as stages write it into their telemetry: the bridge brings other
    /// hosts' stages' telemetry too, whose pids may equal ours.
    host: [u8; x2c_shared::msg::HOST_LEN],
    /// Relay stages' stderr lines into our log.
    echo_stderr: bool,
}

impl Plant {
    fn record(&mut self, e: Exit) {
        if let Some(i) = self.live.iter().position(|p| p.pid == e.pid) {
            self.live.remove(i);
            self.unexpected.push_back(e.clone());
        }
        self.exits.insert(e.pid, e);
    }

    /// Takes every exit and telemetry message that is already there.
    fn absorb(&mut self) {
        while let Ok(e) = self.exits_rx.try_recv() {
            self.record(e);
        }
        for rx in &self.telemetry {
            while let Ok(Some(t)) = rx.try_recv() {
                if t.host == self.host {
                    self.latest.insert(t.pid, t);
                }
            }
        }
    }

    /// Newest running process of `stage`.
    fn pid(&self, stage: Stage) -> Option<u32> {
        self.live
            .iter()
            .rev()
            .find(|p| p.stage == stage)
            .map(|p| p.pid)
    }

    fn spawn_stage(
        &mut self,
        stage: Stage,
        config: &Path,
        generation: u32,
        standby: bool,
    ) -> Result<u32> {
        let bin = bin_dir()?.join(stage.binary());
        let mut args = vec![
            "--config".to_string(),
            config.display().to_string(),
            "--generation".to_string(),
            generation.to_string(),
            "--supervisor-pid".to_string(),
            std::process::id().to_string(),
        ];
        if standby {
            args.push("--standby".into());
        }
        // The stage's lines are logged again here, in a span naming the stage, at their own
        // level (`log::relay`): one format on the supervisor's stderr, text or JSON. A root
        // span: the stage's lines are the stage's, not the supervisor's. The pid is known only
        // after the fork, so the span is made by the first line.
        let echo = self.echo_stderr;
        let pipeline = self.pipeline.clone();
        let span: OnceLock<tracing::Span> = OnceLock::new();
        let on_line = Box::new(move |line: &str| {
            if !echo {
                return;
            }
            let span = span.get_or_init(|| {
                tracing::info_span!(
                    parent: None,
                    "process",
                    pipeline = %pipeline,
                    stage = stage.as_str(),
                    generation
                )
            });
            span.in_scope(|| x2c_shared::log::relay(line));
        });
        let p = self.procs.spawn(stage, &bin, &args, on_line)?;
        let pid = p.pid;
        tracing::debug!(stage = stage.as_str(), pid, generation, standby, "started");
        self.live.push(p);
        Ok(pid)
    }

    /// Waits until `pid`'s exit has been seen or `deadline` passes.
    fn wait_gone(&mut self, pid: u32, deadline: Instant) -> bool {
        loop {
            if self.exits.contains_key(&pid) {
                return true;
            }
            let left = deadline.saturating_duration_since(Instant::now());
            if left.is_zero() {
                return false;
            }
            let exits = self.exits_rx.clone();
            select! {
                recv(exits) -> e => if let Ok(e) = e { self.record(e) },
                default(left) => {}
            }
        }
    }

    /// SIGTERM, up to `grace` to exit, then SIGKILL; returns once it is gone (or has
    /// outlived SIGKILL's wait too, which is logged).
    fn stop(&mut self, pid: u32, grace: Duration) {
        let Some(i) = self.live.iter().position(|p| p.pid == pid) else {
            return; // already exited
        };
        // Out of `live` first: its exit is then expected, not a crash.
        let p = self.live.remove(i);
        p.signal(libc::SIGTERM);
        if self.wait_gone(pid, Instant::now() + grace) {
            return;
        }
        tracing::warn!(
            process = %p.stage.binary(),
            pid,
            grace_ms = grace.as_millis() as u64,
            "did not stop within its grace period; killing it"
        );
        p.signal(libc::SIGKILL);
        if !self.wait_gone(pid, Instant::now() + KILL_WAIT) {
            tracing::error!(
                process = %p.stage.binary(),
                pid,
                wait_ms = KILL_WAIT.as_millis() as u64,
                "outlived SIGKILL"
            );
        }
    }
}

fn grace_of(stage: Stage) -> Duration {
    if stage == Stage::Actuate {
        ACTUATE_STOP_GRACE
    } else {
        STOP_GRACE
    }
}

impl SwapOps for Plant {
    fn spawn(
        &mut self,
        stage: Stage,
        config: &Path,
        generation: u32,
        standby: bool,
    ) -> Result<u32> {
        self.spawn_stage(stage, config, generation, standby)
    }

    fn telemetry(&self, pid: u32) -> Option<Telemetry> {
        self.latest.get(&pid).copied()
    }

    fn exited(&self, pid: u32) -> Option<Exit> {
        self.exits.get(&pid).cloned()
    }

    fn control(
        &mut self,
        stage: Stage,
        kind: ControlKind,
        pid: u32,
        arg: u64,
    ) -> Result<Option<ControlResponse>> {
        let r = self.bus.control_request(
            stage,
            ControlRequest::new(kind, pid, arg),
            Duration::from_secs(2),
        )?;
        Ok(r)
    }

    fn kill(&mut self, pid: u32) {
        let stage = self
            .live
            .iter()
            .find(|p| p.pid == pid)
            .map(|p| p.stage)
            .unwrap_or(Stage::Capture);
        self.stop(pid, grace_of(stage));
    }

    fn reap_dead(&mut self) {
        cleanup::reap_dead_nodes(&self.pipeline);
    }
}

/// A stage that died and is being brought back: first the back-off (until `at`), then its
/// successor (`pid`) has until `deadline` to report ready.
struct Restart {
    dead: Exit,
    at: Instant,
    pid: Option<u32>,
    deadline: Instant,
}

pub struct Supervisor {
    pub config: PipelineConfig,
    pub config_path: PathBuf,
    /// The config each stage runs with. A swap records the new one here, so a later restart
    /// brings back the new stage, not the old.
    pub stage_configs: [PathBuf; 4],
    /// Start count per stage (0 = first start); passed to the stage as `--generation`.
    pub generations: [u32; 4],
    /// Every restart and swap, newest last.
    pub events: Vec<String>,
    crashes: [Vec<Instant>; 4],
    plant: Plant,
    restarts: Vec<Restart>,
    swaps: Desk<SwapTicket>,
    swap_server: Option<SupervisorServer>,
    event_tx: Sender<EventMsg>,
    /// This boot and this run: with each event's index, its name on every host
    /// (`EventMsg::key`).
    event_log: ([u8; 16], u64),
    ticker: Chan<Instant>,
    swap_ticker: Chan<Instant>,
    /// The stages this supervisor runs (all four for `x2c up`, this host's with `--host`).
    managed: Vec<Stage>,
    /// This host's bridge on a multi-host set ([`crate::bridge`]).
    bridge: Option<crate::bridge::Keeper>,
}

impl Supervisor {
    /// Validates the config, reaps what an earlier run left, and starts the stages consumers
    /// first, each one only after the previous reported ready. If any stage fails to start,
    /// everything started so far is stopped and the stage's own one-line error is returned.
    pub fn start(config_path: &Path, echo_stderr: bool) -> Result<Supervisor> {
        Supervisor::start_on(config_path, echo_stderr, None)
    }

    /// [`Supervisor::start`] for one host of a multi-host set (`x2c up --host`): that host's
    /// stages, and first its bridge, which must report ready like a stage.
    pub fn start_on(
        config_path: &Path,
        echo_stderr: bool,
        host: Option<&str>,
    ) -> Result<Supervisor> {
        Supervisor::start_stages_on(config_path, echo_stderr, &Stage::START_ORDER, host)
    }

    /// Like [`Supervisor::start`], for some of the stages (`x2c collect` runs capture and
    /// actuate and is itself the producer of control vectors). They start in [`Stage::START_ORDER`].
    pub fn start_stages(
        config_path: &Path,
        echo_stderr: bool,
        stages: &[Stage],
    ) -> Result<Supervisor> {
        Supervisor::start_stages_on(config_path, echo_stderr, stages, None)
    }

    fn start_stages_on(
        config_path: &Path,
        echo_stderr: bool,
        stages: &[Stage],
        host: Option<&str>,
    ) -> Result<Supervisor> {
        let (config, stages) = Supervisor::prepare(config_path, stages, host)?;
        let mut sup = Supervisor::new(config, config_path, &stages, host, echo_stderr)?;
        let pidf = pid_file(&sup.config);
        // Written only once `sup` exists, so every error path below removes it again (stop()).
        if let Err(e) = std::fs::write(&pidf, std::process::id().to_string()) {
            bail!("writing the pid file {}: {e}", pidf.display());
        }
        if let Err(e) = sup.start_all(host, echo_stderr) {
            sup.stop();
            return Err(e);
        }
        sup.plant.unexpected.clear();
        let running = sup.running();
        sup.event(format!("started {running}"));
        Ok(sup)
    }

    /// The checked config (with `--host`), the stages of this host among `stages`; refuses a
    /// set that is up already and reaps what an earlier run left.
    fn prepare(
        config_path: &Path,
        stages: &[Stage],
        host: Option<&str>,
    ) -> Result<(PipelineConfig, Vec<Stage>)> {
        let mut config = PipelineConfig::load_on(config_path, host)?;
        config.local_host = host.map(str::to_string);
        let stages: Vec<Stage> = match host {
            Some(h) => {
                let here = config.stages_on(h);
                stages
                    .iter()
                    .copied()
                    .filter(|s| here.contains(s))
                    .collect()
            }
            None => stages.to_vec(),
        };
        let pipeline = config.pipeline.name.clone();
        x2c_shared::log::record_pipeline(&pipeline);
        if let Some(pid) = read_pid(&pid_file(&config)) {
            if process_alive(pid) {
                bail!(
                    "pipeline `{pipeline}` is already up (supervisor pid {pid}); `x2c down` first"
                );
            }
        }
        cleanup::reap_dead_nodes(&config.domain());
        std::fs::create_dir_all(config.runtime_dir()).context("creating the runtime directory")?;
        Ok((config, stages))
    }

    /// The supervisor's own ports (telemetry of every stage, swap requests, events); nothing
    /// started yet.
    fn new(
        config: PipelineConfig,
        config_path: &Path,
        stages: &[Stage],
        host: Option<&str>,
        echo_stderr: bool,
    ) -> Result<Supervisor> {
        let bus = Bus::open_on(
            &config.pipeline.name,
            host,
            "x2c-supervisor",
            config.pipeline.mode,
            Duration::from_millis(config.pipeline.block_timeout_ms),
        )?;
        let telemetry = Stage::ALL
            .iter()
            .map(|&st| bus.telemetry_receiver(st))
            .collect::<Result<_, _>>()?;
        let swap_server = Some(bus.supervisor_server()?);
        let event_tx = bus.event_sender()?;
        let config_path =
            std::fs::canonicalize(config_path).unwrap_or_else(|_| config_path.to_path_buf());
        let procs = Procs::new();
        let exits_rx = procs.exits().clone();
        let domain = config.domain();
        Ok(Supervisor {
            config,
            stage_configs: std::array::from_fn(|_| config_path.clone()),
            config_path,
            generations: [0; 4],
            events: Vec::new(),
            crashes: Default::default(),
            plant: Plant {
                procs,
                exits_rx,
                live: Vec::new(),
                exits: HashMap::new(),
                unexpected: VecDeque::new(),
                latest: HashMap::new(),
                telemetry,
                bus,
                pipeline: domain,
                host: x2c_shared::msg::fixed_str(host.unwrap_or("")),
                echo_stderr,
            },
            restarts: Vec::new(),
            swaps: Desk::default(),
            swap_server,
            event_tx,
            event_log: (
                x2c_shared::time::boot_id(),
                x2c_shared::time::monotonic_ns(),
            ),
            ticker: crossbeam_channel::tick(TICK),
            swap_ticker: crossbeam_channel::tick(SWAP_TICK),
            managed: stages.to_vec(),
            bridge: None,
        })
    }

    /// The bridge (on a multi-host set), then the managed stages consumers first, each once
    /// the previous one reported ready. The caller stops what started if this fails.
    fn start_all(&mut self, host: Option<&str>, echo_stderr: bool) -> Result<()> {
        let ready_timeout = ready_timeout(&self.config);
        if let Some(h) = host {
            // First: the local consumers of remote producers are its, and a local producer's
            // handshake waits for the remote consumer through it.
            let mut k = crate::bridge::Keeper::start(
                &self.config,
                &self.config_path,
                h,
                echo_stderr,
                &self.plant.bus,
            )?;
            let ready = k.wait_ready(ready_timeout, signalled);
            // Kept even when it failed to get ready, so that stop() stops it.
            self.bridge = Some(k);
            ready?;
        }
        let order: Vec<Stage> = Stage::START_ORDER
            .into_iter()
            .filter(|s| self.managed.contains(s))
            .collect();
        for st in order {
            let config = self.stage_configs[st.index()].clone();
            let pid = self.plant.spawn_stage(st, &config, 0, false)?;
            self.wait_ready(pid, ready_timeout)?;
        }
        Ok(())
    }

    /// Sleeps until something happens: a child exits, a signal arrives, or the tick (then the
    /// bus is read). Takes in everything that is there.
    fn wait_event(&mut self) {
        let exits = self.plant.exits_rx.clone();
        let signals = signal_channel().1.clone();
        let ticker = if self.swaps.busy().is_some() {
            self.swap_ticker.clone()
        } else {
            self.ticker.clone()
        };
        let bridge_exits = self
            .bridge
            .as_ref()
            .map(|b| b.exits().clone())
            .unwrap_or_else(crossbeam_channel::never);
        select! {
            recv(exits) -> e => if let Ok(e) = e { self.plant.record(e) },
            recv(signals) -> _ => {},
            recv(ticker) -> _ => self.event_tx.offer_history(),
            recv(bridge_exits) -> e => if let (Ok(e), Some(b)) = (e, self.bridge.as_mut()) { b.record(e) },
        }
        self.plant.absorb();
    }

    /// Waits until process `pid` reports it left `starting` (model loaded, warmed up,
    /// connected). Fails with the process's own last stderr line if it exits first; a 78
    /// exit is a [`exit::ConfigFault`].
    fn wait_ready(&mut self, pid: u32, timeout: Duration) -> Result<()> {
        let deadline = Instant::now() + timeout;
        loop {
            if self
                .plant
                .latest
                .get(&pid)
                .is_some_and(|t| t.state != StageState::Starting as u32)
            {
                return Ok(());
            }
            if let Some(e) = self.plant.exits.get(&pid) {
                if e.permanent() {
                    // A permanent configuration error: no restart can fix it.
                    return Err(exit::ConfigFault::new(e.message()).into());
                }
                bail!("{}", e.message());
            }
            let stage = self
                .plant
                .live
                .iter()
                .find(|p| p.pid == pid)
                .map(|p| p.stage);
            let name = stage.map(|s| s.binary()).unwrap_or("the stage");
            if Instant::now() > deadline {
                bail!("{name} (pid {pid}) did not report ready within {timeout:?}");
            }
            if signalled() {
                bail!("interrupted while starting {name}");
            }
            self.wait_event();
        }
    }

    /// Reads all new telemetry (and exits).
    pub fn poll_telemetry(&mut self) {
        self.plant.absorb();
    }

    /// Runs the event loop (no restarts, no swaps) until `cond` holds or `timeout` passes;
    /// true if it held.
    pub fn wait_for(
        &mut self,
        timeout: Duration,
        mut cond: impl FnMut(&Supervisor) -> bool,
    ) -> bool {
        let deadline = Instant::now() + timeout;
        loop {
            self.plant.absorb();
            if cond(self) {
                return true;
            }
            if Instant::now() > deadline || signalled() {
                return false;
            }
            self.wait_event();
        }
    }

    /// Records an event: the log, the in-memory list, and the bus (the monitor's event log).
    pub fn event(&mut self, msg: String) {
        tracing::info!("{msg}");
        self.events.push(msg);
        let _ = self.event_tx.send(EventMsg {
            t_ns: x2c_shared::time::monotonic_ns(),
            boot: self.event_log.0,
            log_id: self.event_log.1,
            index: self.events.len() as u64,
            text: fixed_str(self.events.last().map(String::as_str).unwrap_or_default()),
        });
    }

    /// Newest telemetry of the stage's current process.
    pub fn telemetry(&self, stage: Stage) -> Option<Telemetry> {
        self.pid(stage)
            .and_then(|pid| self.plant.latest.get(&pid).copied())
    }

    /// Pid of the stage's current (newest) process.
    pub fn pid(&self, stage: Stage) -> Option<u32> {
        self.plant.pid(stage)
    }

    /// `stage=pid` of every running process.
    pub fn pids(&self) -> Vec<(Stage, u32)> {
        self.plant.live.iter().map(|p| (p.stage, p.pid)).collect()
    }

    /// [`Supervisor::pids`] as one line: `actuate=12 regress=15 ...`.
    pub fn running(&self) -> String {
        let pids: Vec<String> = self
            .pids()
            .iter()
            .map(|(stage, pid)| format!("{}={pid}", stage.as_str()))
            .collect();
        pids.join(" ")
    }

    /// Watches the stages until `done` says so, a signal arrives, or a stage exits for good.
    /// A stage that dies is restarted with back-off while the restart budget lasts
    /// (`supervisor.max_restarts` within `restart_window_s`); past it supervision ends with
    /// that exit and the caller stops the set (actuate last, easing to neutral). A stage that
    /// exits 78 is never restarted. While a stage is down, the actuator's input goes stale.
    /// Swap requests are served here too.
    pub fn supervise(&mut self, mut done: impl FnMut(&Supervisor) -> bool) -> Outcome {
        loop {
            if signalled() {
                return Outcome::Signal;
            }
            let now = Instant::now();
            while let Some(e) = self.plant.unexpected.pop_front() {
                // A swap's processes are the swap's; a restarting stage's successor is its
                // restart's (both read the exit from `plant.exits`).
                if self.swaps.owns(e.pid) || self.restarts.iter().any(|r| r.pid == Some(e.pid)) {
                    continue;
                }
                if let Some(out) = self.on_crash(e, now) {
                    return out;
                }
            }
            if let Some(out) = self.step_restarts(now) {
                return out;
            }
            if let Some(b) = self.bridge.as_mut() {
                let restarted = b.step(now);
                let out = b.outcome();
                if let Some(msg) = restarted {
                    self.event(msg);
                }
                if let Some(end) = out {
                    return Outcome::BridgeExited {
                        message: end.message,
                        permanent: end.permanent,
                    };
                }
            }
            self.serve_swaps(now);
            if let Some(out) = self.restart_missing(now) {
                return out;
            }
            if done(self) {
                return Outcome::Done;
            }
            if self.swaps.busy().is_none() && self.restarts.is_empty() {
                self.plant.exits.clear();
            }
            self.wait_event();
        }
    }

    /// A stage exited by itself: schedule its restart after back-off, or end supervision if
    /// it exited 78 or is past its restart budget.
    fn on_crash(&mut self, dead: Exit, now: Instant) -> Option<Outcome> {
        let why = if dead.permanent() {
            Err(exit::ConfigFault::new("it exited 78, a permanent configuration error").into())
        } else {
            self.restart_budget(dead.stage, now)
        };
        match why {
            Ok(backoff) => {
                tracing::debug!(
                    stage = dead.stage.as_str(),
                    backoff_ms = backoff.as_millis() as u64,
                    "restarting after a back-off"
                );
                self.restarts.push(Restart {
                    dead,
                    at: now + backoff,
                    pid: None,
                    deadline: now,
                });
                None
            }
            Err(why) => Some(self.not_restarted(dead, why)),
        }
    }

    fn not_restarted(&mut self, dead: Exit, why: anyhow::Error) -> Outcome {
        self.event(format!(
            "stage {} (pid {}) {}; not restarted: {why:#}",
            dead.stage.as_str(),
            dead.pid,
            dead.how
        ));
        Outcome::StageExited {
            stage: dead.stage,
            pid: dead.pid,
            how: dead.how,
            last_err: dead.last_err,
            permanent: why.downcast_ref::<exit::ConfigFault>().is_some(),
            why_not_restarted: format!("{why:#}"),
        }
    }

    /// The back-off before the next restart of `stage`, or why there is none.
    fn restart_budget(&mut self, stage: Stage, now: Instant) -> Result<Duration> {
        let policy = &self.config.supervisor;
        if policy.max_restarts == 0 {
            bail!("restarts are off (supervisor.max_restarts = 0)");
        }
        let window = Duration::from_secs_f64(policy.restart_window_s.max(0.0));
        let crashes = &mut self.crashes[stage.index()];
        crashes.retain(|t| now.duration_since(*t) < window);
        crashes.push(now);
        let n = crashes.len() as u32;
        if n > policy.max_restarts {
            bail!(
                "it failed {n} times within {:.0} s (supervisor.max_restarts = {})",
                window.as_secs_f64(),
                policy.max_restarts
            );
        }
        Ok(Duration::from_millis(
            policy
                .restart_backoff_ms
                .saturating_mul(1 << (n - 1).min(6)),
        ))
    }

    /// Advances every restart: start the successor once its back-off is over, then wait for it
    /// to report ready. A successor that fails ends supervision (its message says why).
    fn step_restarts(&mut self, now: Instant) -> Option<Outcome> {
        let mut i = 0;
        while i < self.restarts.len() {
            let stage = self.restarts[i].dead.stage;
            match self.restarts[i].pid {
                None if now < self.restarts[i].at => {}
                None => {
                    // What the dead process left (ports, connections) must go before its
                    // successor opens the same services; this also releases producers
                    // blocked on its full buffers.
                    cleanup::reap_dead_nodes(&self.config.domain());
                    self.generations[stage.index()] += 1;
                    let config = self.stage_configs[stage.index()].clone();
                    let generation = self.generations[stage.index()];
                    match self.plant.spawn_stage(stage, &config, generation, false) {
                        Ok(pid) => {
                            let r = &mut self.restarts[i];
                            r.pid = Some(pid);
                            r.deadline = now + ready_timeout(&self.config);
                        }
                        Err(e) => {
                            let r = self.restarts.remove(i);
                            return Some(self.not_restarted(r.dead, e));
                        }
                    }
                }
                Some(pid) => {
                    let ready = self
                        .plant
                        .latest
                        .get(&pid)
                        .is_some_and(|t| t.state != StageState::Starting as u32);
                    let failed = match self.plant.exits.get(&pid) {
                        Some(e) if e.permanent() => {
                            Some(exit::ConfigFault::new(e.message()).into())
                        }
                        Some(e) => Some(anyhow!("{}", e.message())),
                        None if now > self.restarts[i].deadline => {
                            self.plant.stop(pid, STOP_GRACE);
                            Some(anyhow!(
                                "{} (pid {pid}) did not report ready within {:?}",
                                stage.binary(),
                                ready_timeout(&self.config)
                            ))
                        }
                        None => None,
                    };
                    if ready {
                        let r = self.restarts.remove(i);
                        let msg = format!(
                            "stage {} (pid {}) {}; restarted as pid {pid} (generation {})",
                            stage.as_str(),
                            r.dead.pid,
                            r.dead.how,
                            self.generations[stage.index()]
                        );
                        self.event(msg);
                        continue;
                    }
                    if let Some(why) = failed {
                        let r = self.restarts.remove(i);
                        return Some(self.not_restarted(r.dead, why));
                    }
                }
            }
            i += 1;
        }
        None
    }

    /// Takes new swap requests and advances the running swap.
    fn serve_swaps(&mut self, now: Instant) {
        let mut finished = Vec::new();
        if let Some(server) = &self.swap_server {
            while let Ok(Some(ticket)) = server.receive() {
                if !self.restarts.is_empty() {
                    ticket.answer(swap::refusal("a stage is being restarted; try again"));
                    continue;
                }
                let req = *ticket.request();
                let pids: [Option<u32>; 4] = Stage::ALL.map(|s| self.plant.pid(s));
                let (config, stage_configs, generations) =
                    (&self.config, &self.stage_configs, &self.generations);
                let plan = || plan_swap(config, stage_configs, generations, &pids, &req);
                if let Some(done) = self.swaps.offer(ticket, plan, &mut self.plant, now) {
                    finished.push(done);
                }
            }
        }
        if let Some(done) = self.swaps.step(&mut self.plant, now) {
            finished.push(done);
        }
        for (ticket, result) in finished {
            match result {
                Ok(s) => {
                    self.stage_configs[s.stage.index()] = s.config.clone();
                    self.generations[s.stage.index()] = s.generation;
                    self.event(s.message.clone());
                    ticket.answer(s.response());
                }
                Err(e) => {
                    let msg = format!("{e:#}");
                    self.event(format!("swap refused: {msg}"));
                    ticket.answer(swap::refusal(&msg));
                }
            }
        }
    }

    /// A failed swap can leave a stage without a process (the old one drained, its
    /// replacement failed): that is a crash, restarted like one. Every managed stage has a
    /// process, a restart under way, or a swap that owns it.
    fn restart_missing(&mut self, now: Instant) -> Option<Outcome> {
        if self.swaps.busy().is_some() {
            return None;
        }
        for stage in self.managed.clone() {
            let restarting = self.restarts.iter().any(|r| r.dead.stage == stage);
            if self.plant.pid(stage).is_none() && !restarting {
                let dead = Exit {
                    pid: 0,
                    stage,
                    how: "was left without a process by a failed swap".into(),
                    code: None,
                    last_err: String::new(),
                };
                if let Some(out) = self.on_crash(dead, now) {
                    return Some(out);
                }
            }
        }
        None
    }

    /// Stops the stages in [`Stage::STOP_ORDER`] (SIGTERM, grace, then SIGKILL), reaps what any dead
    /// stage left in shared memory and removes the pid file.
    pub fn stop(&mut self) {
        if let Some(ticket) = self.swaps.abandon() {
            ticket.answer(swap::refusal("the supervisor is stopping"));
        }
        self.restarts.clear();
        for st in Stage::STOP_ORDER {
            while let Some(pid) = self.plant.pid(st) {
                self.plant.stop(pid, grace_of(st));
            }
        }
        if let Some(b) = self.bridge.as_mut() {
            b.stop();
        }
        self.swap_server = None;
        cleanup::reap_dead_nodes(&self.config.domain());
        let _ = std::fs::remove_file(pid_file(&self.config));
    }
}

/// Checks a swap request against the running set and says what it will do.
fn plan_swap(
    config: &PipelineConfig,
    stage_configs: &[PathBuf; 4],
    generations: &[u32; 4],
    pids: &[Option<u32>; 4],
    req: &x2c_shared::msg::SwapRequest,
) -> Result<(Plan, Timeouts)> {
    let (stage, kind, path) = swap::requested(req)?;
    let generation = generations[stage.index()] + 1;
    let new_config = match kind {
        SwapKind::Model => {
            let out = config
                .runtime_dir()
                .join(format!("regress.gen{generation}.toml"));
            swap::config_with_model(&stage_configs[stage.index()], &path, &out)?
        }
        SwapKind::Config => path,
    };
    let new_cfg = PipelineConfig::load(&new_config)?;
    if new_cfg.pipeline.name != config.pipeline.name
        || new_cfg.pipeline.mode != config.pipeline.mode
    {
        bail!(
            "a swap cannot change `pipeline.name` or `pipeline.mode` ({})",
            new_config.display()
        );
    }
    let old_pid = pids[stage.index()].context("the stage is not running")?;
    Ok((
        Plan {
            stage,
            config: new_config,
            generation,
            old_pid,
            previous_config: stage_configs[stage.index()].clone(),
            previous_generation: generations[stage.index()],
        },
        Timeouts::with_ready(ready_timeout(config)),
    ))
}

impl Drop for Supervisor {
    fn drop(&mut self) {
        if !self.plant.live.is_empty() {
            self.stop();
        }
    }
}

pub fn ready_timeout(cfg: &PipelineConfig) -> Duration {
    Duration::from_secs_f64(cfg.supervisor.ready_timeout_s.max(1.0))
}

pub fn read_pid(path: &Path) -> Option<u32> {
    std::fs::read_to_string(path).ok()?.trim().parse().ok()
}

/// True while `pid` runs (a zombie - exited, not yet reaped - counts as gone).
pub fn process_alive(pid: u32) -> bool {
    let Ok(stat) = std::fs::read_to_string(format!("/proc/{pid}/stat")) else {
        return false;
    };
    let state = stat
        .rsplit(')')
        .next()
        .and_then(|s| s.split_whitespace().next())
        .unwrap_or("");
    state != "Z" && state != "X"
}

/// `x2c up`'s flags.
#[derive(Debug, clap::Args)]
pub struct UpArgs {
    /// Pipeline config file (TOML).
    #[arg(long)]
    pub config: PathBuf,
    /// On a multi-host config (`[hosts]`): the host this machine is; starts that host's
    /// stages and its bridge.
    #[arg(long)]
    pub host: Option<String>,
}

/// `x2c up`.
pub fn cli(a: UpArgs) -> Result<()> {
    up(&a.config, a.host.as_deref())
}

/// `x2c up`: start, supervise until a signal or a stage fails for good, stop in order.
pub fn up(config_path: &Path, host: Option<&str>) -> Result<()> {
    install_signal_handlers();
    let mut sup = match Supervisor::start_on(config_path, true, host) {
        Ok(s) => s,
        Err(e) => {
            // What the stages that did start made (they were stopped already).
            if let Ok(cfg) = PipelineConfig::load_on(config_path, host) {
                crate::cleanup::remove_leftovers(&x2c_shared::bus::domain(
                    &cfg.pipeline.name,
                    host,
                ));
            }
            return Err(e);
        }
    };
    tracing::info!(
        pipeline = %sup.config.pipeline.name,
        pids = sup.running(),
        "pipeline running; Ctrl-C stops it"
    );
    let outcome = sup.supervise(|_| false);
    sup.stop();
    let domain = sup.config.domain();
    drop(sup);
    let left = crate::cleanup::remove_leftovers(&domain);
    tracing::debug!(
        dead_nodes = left.dead_nodes,
        live_nodes = left.live_nodes,
        global_segment = left.global_segment,
        domain = %domain,
        "leftovers of the pipeline's domain removed"
    );
    match outcome {
        Outcome::StageExited {
            stage,
            pid,
            how,
            last_err,
            permanent,
            why_not_restarted,
        } => {
            let detail = if last_err.is_empty() || how.contains("signal") {
                String::new()
            } else {
                format!(": {last_err}")
            };
            let msg = format!("stage {} (pid {pid}) {how}{detail}; not restarted ({why_not_restarted}); stopped the set", stage.as_str());
            if permanent {
                return Err(exit::ConfigFault::new(msg).into());
            }
            bail!("{msg}");
        }
        Outcome::BridgeExited { message, permanent } => {
            let msg = format!("{message}; stopped this host's stages");
            if permanent {
                return Err(exit::ConfigFault::new(msg).into());
            }
            bail!("{msg}");
        }
        _ => {
            tracing::info!("stopped");
            Ok(())
        }
    }
}
