//! `x2c up`: starts the four stages as separate OS processes, watches them, restarts a stage
//! that dies (with back-off, within a budget), serves `x2c swap`, and stops them in order.
//!
//! Each child gets its own process group (a Ctrl-C in the terminal reaches only the
//! supervisor, which then stops the stages in order) and a parent-death signal (if the
//! supervisor itself dies, the kernel sends SIGTERM to every stage, so nothing is orphaned).

use std::collections::HashMap;
use std::io::{BufRead, BufReader};
use std::os::unix::process::{CommandExt, ExitStatusExt};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use x2c_shared::bus::{Bus, Receiver, Sender, SupervisorServer};
use x2c_shared::config::PipelineConfig;
use x2c_shared::msg::{fixed_str, EventMsg, Stage, StageState, Telemetry};

use crate::cleanup;
use x2c_shared::exit;

/// Stop order: the source first, the actuator last so it can finish its stop sequence.
pub const STOP_ORDER: [Stage; 4] = [Stage::Capture, Stage::Warp, Stage::Regress, Stage::Actuate];
/// Start order: consumers first, so each producer finds its consumer.
pub const START_ORDER: [Stage; 4] = [Stage::Actuate, Stage::Regress, Stage::Warp, Stage::Capture];

/// Grace period after SIGTERM before SIGKILL; the actuator gets more for its stop sequence.
pub const STOP_GRACE: Duration = Duration::from_secs(3);
pub const ACTUATE_STOP_GRACE: Duration = Duration::from_secs(6);
/// Longest wait for an exited stage's stderr to reach end of file.
const STDERR_EOF_WAIT: Duration = Duration::from_millis(500);

static SIGNALLED: AtomicBool = AtomicBool::new(false);

extern "C" fn on_signal(_: libc::c_int) {
    SIGNALLED.store(true, Ordering::SeqCst);
}

pub fn install_signal_handlers() {
    // SAFETY: the handler only stores to an atomic.
    unsafe {
        libc::signal(libc::SIGINT, on_signal as *const () as libc::sighandler_t);
        libc::signal(libc::SIGTERM, on_signal as *const () as libc::sighandler_t);
    }
}

pub fn signalled() -> bool {
    SIGNALLED.load(Ordering::SeqCst)
}

/// Directory holding the stage binaries: `X2C_BIN_DIR`, else beside this executable.
pub fn bin_dir() -> Result<PathBuf> {
    if let Some(d) = std::env::var_os("X2C_BIN_DIR") {
        return Ok(PathBuf::from(d));
    }
    let exe = std::env::current_exe().context("locating the x2c executable")?;
    Ok(exe
        .parent()
        .context("x2c executable has no directory")?
        .to_path_buf())
}

pub fn pid_file(cfg: &PipelineConfig) -> PathBuf {
    cfg.runtime_dir().join("supervisor.pid")
}

/// A running stage process.
pub struct StageProc {
    pub stage: Stage,
    pub child: Child,
    pub pid: u32,
    /// Last line the stage wrote to stderr (its error, if it failed).
    pub last_err: Arc<Mutex<String>>,
    /// Closed by the stderr reader at end of file: the last line is then final.
    stderr_eof: std::sync::mpsc::Receiver<()>,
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
}

pub struct Supervisor {
    pub config: PipelineConfig,
    pub config_path: PathBuf,
    pub procs: Vec<StageProc>,
    /// The config each stage runs with. A swap records the new one here, so a later restart
    /// brings back the new stage, not the old.
    pub stage_configs: [PathBuf; 4],
    /// Start count per stage (0 = first start); passed to the stage as `--generation`.
    pub generations: [u32; 4],
    /// Every restart and swap, newest last.
    pub events: Vec<String>,
    crashes: [Vec<Instant>; 4],
    /// The supervisor's own node: telemetry subscriptions, control requests, swap server.
    bus: Bus,
    telemetry: Vec<Receiver<Telemetry>>,
    /// Newest telemetry per process (two processes of a stage publish during a swap).
    latest: HashMap<u32, Telemetry>,
    swap_server: Option<SupervisorServer>,
    event_tx: Sender<EventMsg>,
    /// Forward stages' stderr lines to our stderr (prefixed).
    pub echo_stderr: bool,
}

pub fn describe(status: std::process::ExitStatus) -> String {
    if let Some(sig) = status.signal() {
        let name = match sig {
            libc::SIGKILL => " (SIGKILL)",
            libc::SIGSEGV => " (SIGSEGV)",
            libc::SIGABRT => " (SIGABRT)",
            libc::SIGTERM => " (SIGTERM)",
            _ => "",
        };
        format!("was killed by signal {sig}{name}")
    } else {
        format!("exited with status {}", status.code().unwrap_or(-1))
    }
}

impl Supervisor {
    /// Validates the config, reaps what an earlier run left, and starts the stages consumers
    /// first, each one only after the previous reported ready. If any stage fails to start,
    /// everything started so far is stopped and the stage's own one-line error is returned.
    pub fn start(config_path: &Path, echo_stderr: bool) -> Result<Supervisor> {
        let config = PipelineConfig::load(config_path)?;
        let pipeline = config.pipeline.name.clone();
        x2c_shared::log::record_pipeline(&pipeline);
        let pidf = pid_file(&config);
        if let Some(pid) = read_pid(&pidf) {
            if process_alive(pid) {
                bail!(
                    "pipeline `{pipeline}` is already up (supervisor pid {pid}); `x2c down` first"
                );
            }
        }
        cleanup::reap_dead_nodes(&pipeline);
        std::fs::create_dir_all(config.runtime_dir()).context("creating the runtime directory")?;
        let bus = Bus::open(
            &pipeline,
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
        let ready_timeout = ready_timeout(&config);
        let mut sup = Supervisor {
            config,
            stage_configs: std::array::from_fn(|_| config_path.clone()),
            config_path,
            procs: Vec::new(),
            generations: [0; 4],
            events: Vec::new(),
            crashes: Default::default(),
            bus,
            telemetry,
            latest: HashMap::new(),
            swap_server,
            event_tx,
            echo_stderr,
        };
        // Written only once `sup` exists, so every error path below removes it again (stop()).
        if let Err(e) = std::fs::write(&pidf, std::process::id().to_string()) {
            bail!("writing the pid file {}: {e}", pidf.display());
        }
        for st in START_ORDER {
            let started = sup
                .spawn(st)
                .and_then(|pid| sup.wait_ready(pid, ready_timeout));
            if let Err(e) = started {
                sup.stop();
                return Err(e);
            }
        }
        Ok(sup)
    }

    /// Starts a process of `stage` with its recorded config and generation and adds it to
    /// `procs` (a swap briefly has two processes of one stage). Returns its pid.
    pub(crate) fn spawn(&mut self, stage: Stage) -> Result<u32> {
        let config = self.stage_configs[stage.index()].clone();
        self.spawn_with(stage, &config, self.generations[stage.index()])
    }

    /// Starts a swap replacement (`--standby`).
    pub(crate) fn spawn_standby(
        &mut self,
        stage: Stage,
        config: &Path,
        generation: u32,
    ) -> Result<u32> {
        self.spawn_cmd(stage, config, generation, true)
    }

    pub(crate) fn spawn_with(
        &mut self,
        stage: Stage,
        config: &Path,
        generation: u32,
    ) -> Result<u32> {
        self.spawn_cmd(stage, config, generation, false)
    }

    fn spawn_cmd(
        &mut self,
        stage: Stage,
        config: &Path,
        generation: u32,
        standby: bool,
    ) -> Result<u32> {
        let bin = bin_dir()?.join(stage.binary());
        let mut cmd = Command::new(&bin);
        cmd.arg("--config")
            .arg(config)
            .arg("--generation")
            .arg(generation.to_string());
        if standby {
            cmd.arg("--standby");
        }
        cmd.stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(Stdio::piped());
        cmd.process_group(0);
        // SAFETY: prctl is async-signal-safe; nothing else runs between fork and exec.
        unsafe {
            cmd.pre_exec(|| {
                if libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM) != 0 {
                    return Err(std::io::Error::last_os_error());
                }
                Ok(())
            });
        }
        let mut child = cmd
            .spawn()
            .with_context(|| format!("starting {}", bin.display()))?;
        let pid = child.id();
        let last_err = Arc::new(Mutex::new(String::new()));
        let (eof_tx, stderr_eof) = std::sync::mpsc::channel::<()>();
        if let Some(err) = child.stderr.take() {
            let last = last_err.clone();
            let echo = self.echo_stderr;
            let name = stage.as_str();
            // The stage's lines are logged again here, in a span naming the stage, at their
            // own level (`log::relay`): one format on the supervisor's stderr, text or JSON.
            // A root span: the stage's lines are the stage's, not the supervisor's.
            let span = tracing::info_span!(
                parent: None,
                "process",
                pipeline = %self.config.pipeline.name,
                stage = name,
                pid,
                generation = self.generations[stage.index()]
            );
            std::thread::spawn(move || {
                for line in BufReader::new(err).lines().map_while(Result::ok) {
                    if echo {
                        span.in_scope(|| x2c_shared::log::relay(&line));
                    }
                    if let Ok(mut l) = last.lock() {
                        *l = x2c_shared::log::message_of(&line);
                    }
                }
                drop(eof_tx); // end of file: the stage's last line is in `last`
            });
        }
        self.procs.push(StageProc {
            stage,
            child,
            pid,
            last_err,
            stderr_eof,
        });
        Ok(pid)
    }

    /// The exited stage's last stderr line, read to end of file. Bounded: a child of the stage
    /// (ffmpeg, say) may still hold the pipe open after the stage itself has gone.
    fn last_err_of(p: &StageProc) -> String {
        let _ = p.stderr_eof.recv_timeout(STDERR_EOF_WAIT);
        p.last_err.lock().map(|s| s.clone()).unwrap_or_default()
    }

    /// Waits until process `pid` reports it left `starting` (model loaded, warmed up,
    /// connected). Fails with the process's own last stderr line if it exits first.
    pub(crate) fn wait_ready(&mut self, pid: u32, timeout: Duration) -> Result<()> {
        let start = Instant::now();
        loop {
            self.poll_telemetry();
            if self
                .latest
                .get(&pid)
                .is_some_and(|t| t.state != StageState::Starting as u32)
            {
                return Ok(());
            }
            let p = self
                .procs
                .iter_mut()
                .find(|p| p.pid == pid)
                .context("stage process vanished")?;
            if let Some(status) = p.child.try_wait()? {
                let err = Self::last_err_of(p);
                let err = if err.is_empty() {
                    format!("{} {}", p.stage.binary(), describe(status))
                } else {
                    err
                };
                if status.code() == Some(exit::CONFIG) {
                    // A permanent configuration error: no restart can fix it.
                    return Err(exit::ConfigFault::new(err).into());
                }
                bail!("{err}");
            }
            if start.elapsed() > timeout {
                bail!(
                    "{} (pid {pid}) did not report ready within {timeout:?}",
                    p.stage.binary()
                );
            }
            if signalled() {
                bail!("interrupted while starting {}", p.stage.binary());
            }
            std::thread::sleep(Duration::from_millis(10));
        }
    }

    /// Reads all new telemetry.
    pub fn poll_telemetry(&mut self) {
        for rx in &self.telemetry {
            while let Ok(Some(t)) = rx.try_recv() {
                self.latest.insert(t.pid, t);
            }
        }
    }

    pub fn bus(&self) -> &Bus {
        &self.bus
    }

    /// Records an event: stderr, the in-memory list, and the bus (the monitor's event log).
    pub fn event(&mut self, msg: String) {
        tracing::info!("{msg}");
        let _ = self.event_tx.send(EventMsg {
            t_ns: x2c_shared::time::monotonic_ns(),
            text: fixed_str(&msg),
        });
        self.events.push(msg);
    }

    /// Newest telemetry of the stage's current process.
    pub fn telemetry(&self, stage: Stage) -> Option<Telemetry> {
        self.pid(stage)
            .and_then(|pid| self.latest.get(&pid).copied())
    }

    pub fn telemetry_of_pid(&self, pid: u32) -> Option<Telemetry> {
        self.latest.get(&pid).copied()
    }

    /// Pid of the stage's current (newest) process.
    pub fn pid(&self, stage: Stage) -> Option<u32> {
        self.procs
            .iter()
            .rev()
            .find(|p| p.stage == stage)
            .map(|p| p.pid)
    }

    /// Watches the stages until `done` says so, a signal arrives, or a stage exits for good.
    /// A stage that dies is restarted with back-off while the restart budget lasts
    /// (`supervisor.max_restarts` within `restart_window_s`); past it supervision ends with
    /// that exit and the caller stops the set (actuate last, easing to neutral). While a stage
    /// is down, the actuator's input goes stale. Swap requests are served here too.
    pub fn supervise(&mut self, mut done: impl FnMut(&Supervisor) -> bool) -> Outcome {
        loop {
            self.poll_telemetry();
            if let Some((stage, pid, how, last_err, permanent)) = self.reap_exited() {
                let restarted = if permanent {
                    Err(
                        exit::ConfigFault::new("it exited 78, a permanent configuration error")
                            .into(),
                    )
                } else {
                    self.restart(stage)
                };
                match restarted {
                    Ok(new_pid) => {
                        let msg = format!(
                            "stage {} (pid {pid}) {how}; restarted as pid {new_pid} (generation {})",
                            stage.as_str(),
                            self.generations[stage.index()]
                        );
                        self.event(msg);
                        continue;
                    }
                    Err(why) => {
                        self.event(format!(
                            "stage {} (pid {pid}) {how}; not restarted: {why:#}",
                            stage.as_str()
                        ));
                        return Outcome::StageExited {
                            stage,
                            pid,
                            how,
                            last_err,
                            permanent: why.downcast_ref::<exit::ConfigFault>().is_some(),
                            why_not_restarted: format!("{why:#}"),
                        };
                    }
                }
            }
            self.serve_swaps();
            if signalled() {
                return Outcome::Signal;
            }
            if done(self) {
                return Outcome::Done;
            }
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    /// Takes one exited stage process out of `procs`, if any; the bool says it exited 78 (a
    /// permanent configuration error).
    fn reap_exited(&mut self) -> Option<(Stage, u32, String, String, bool)> {
        let idx = self
            .procs
            .iter_mut()
            .position(|p| matches!(p.child.try_wait(), Ok(Some(_))))?;
        let mut p = self.procs.remove(idx);
        let status = p.child.wait();
        let permanent = status
            .as_ref()
            .is_ok_and(|s| s.code() == Some(exit::CONFIG));
        let how = status
            .map(describe)
            .unwrap_or_else(|e| format!("vanished ({e})"));
        let last_err = Self::last_err_of(&p);
        Some((p.stage, p.pid, how, last_err, permanent))
    }

    /// Restarts a dead stage within the budget, after back-off. Errors say why not.
    fn restart(&mut self, stage: Stage) -> Result<u32> {
        let policy = self.config.supervisor.clone();
        if policy.max_restarts == 0 {
            bail!("restarts are off (supervisor.max_restarts = 0)");
        }
        let window = Duration::from_secs_f64(policy.restart_window_s.max(0.0));
        let crashes = &mut self.crashes[stage.index()];
        crashes.retain(|t| t.elapsed() < window);
        crashes.push(Instant::now());
        let n = crashes.len() as u32;
        if n > policy.max_restarts {
            bail!(
                "it failed {n} times within {:.0} s (supervisor.max_restarts = {})",
                window.as_secs_f64(),
                policy.max_restarts
            );
        }
        let backoff = Duration::from_millis(
            policy
                .restart_backoff_ms
                .saturating_mul(1 << (n - 1).min(6)),
        );
        let until = Instant::now() + backoff;
        while Instant::now() < until {
            if signalled() {
                bail!("interrupted");
            }
            self.serve_swaps_refusing();
            std::thread::sleep(Duration::from_millis(10));
        }
        // What the dead process left (ports, connections) must go before its successor opens
        // the same services; this also releases producers blocked on its full buffers.
        cleanup::reap_dead_nodes(&self.config.pipeline.name);
        self.generations[stage.index()] += 1;
        let pid = self.spawn(stage)?;
        if let Err(e) = self.wait_ready(pid, ready_timeout(&self.config)) {
            self.kill_pid(pid);
            return Err(e);
        }
        Ok(pid)
    }

    /// SIGTERM, then SIGKILL after the grace period, for one of our processes.
    pub(crate) fn kill_pid(&mut self, pid: u32) {
        let Some(idx) = self.procs.iter().position(|p| p.pid == pid) else {
            return;
        };
        let mut p = self.procs.remove(idx);
        stop_proc(&mut p, STOP_GRACE);
    }

    /// Waits up to `timeout` for process `pid` to exit by itself; false if it is still there.
    pub(crate) fn wait_exit(&mut self, pid: u32, timeout: Duration) -> bool {
        let start = Instant::now();
        while start.elapsed() < timeout {
            let Some(idx) = self.procs.iter().position(|p| p.pid == pid) else {
                return true;
            };
            if matches!(self.procs[idx].child.try_wait(), Ok(Some(_))) {
                self.procs.remove(idx);
                return true;
            }
            self.poll_telemetry();
            std::thread::sleep(Duration::from_millis(5));
        }
        false
    }

    fn serve_swaps(&mut self) {
        let Some(server) = self.swap_server.take() else {
            return;
        };
        let _ = server.serve_one(|req| crate::swap::handle(self, req));
        self.swap_server = Some(server);
    }

    fn serve_swaps_refusing(&mut self) {
        if let Some(server) = &self.swap_server {
            let _ = server
                .serve_one(|req| crate::swap::refuse(req, "a stage is being restarted; try again"));
        }
    }

    /// Stops the stages in [`STOP_ORDER`] (SIGTERM, grace, then SIGKILL), reaps what any dead
    /// stage left in shared memory and removes the pid file.
    pub fn stop(&mut self) {
        for st in STOP_ORDER {
            while let Some(idx) = self.procs.iter().position(|p| p.stage == st) {
                let mut p = self.procs.remove(idx);
                let grace = if st == Stage::Actuate {
                    ACTUATE_STOP_GRACE
                } else {
                    STOP_GRACE
                };
                stop_proc(&mut p, grace);
            }
        }
        self.swap_server = None;
        cleanup::reap_dead_nodes(&self.config.pipeline.name);
        let _ = std::fs::remove_file(pid_file(&self.config));
    }
}

impl Drop for Supervisor {
    fn drop(&mut self) {
        if !self.procs.is_empty() {
            self.stop();
        }
    }
}

pub fn ready_timeout(cfg: &PipelineConfig) -> Duration {
    Duration::from_secs_f64(cfg.supervisor.ready_timeout_s.max(1.0))
}

/// SIGTERM, wait up to `grace`, then SIGKILL.
pub fn stop_proc(p: &mut StageProc, grace: Duration) {
    if matches!(p.child.try_wait(), Ok(Some(_))) {
        return;
    }
    // SAFETY: kill has no memory-safety preconditions; pid is our own child.
    unsafe { libc::kill(p.pid as i32, libc::SIGTERM) };
    let start = Instant::now();
    loop {
        match p.child.try_wait() {
            Ok(Some(_)) => return,
            Ok(None) if start.elapsed() < grace => std::thread::sleep(Duration::from_millis(10)),
            _ => {
                tracing::warn!(
                    "{} (pid {}) did not stop within {grace:?}; killing it",
                    p.stage.binary(),
                    p.pid
                );
                let _ = p.child.kill();
                let _ = p.child.wait();
                return;
            }
        }
    }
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

/// `x2c up`: start, supervise until a signal or a stage fails for good, stop in order.
pub fn up(config_path: &Path) -> Result<()> {
    install_signal_handlers();
    let mut sup = Supervisor::start(config_path, true)?;
    let pids: Vec<String> = sup
        .procs
        .iter()
        .map(|p| format!("{}={}", p.stage.as_str(), p.pid))
        .collect();
    tracing::info!(
        "pipeline `{}` running ({}); Ctrl-C stops it",
        sup.config.pipeline.name,
        pids.join(" ")
    );
    let outcome = sup.supervise(|_| false);
    sup.stop();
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
        _ => {
            tracing::info!("stopped");
            Ok(())
        }
    }
}
