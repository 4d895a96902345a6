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
//! Actuate (the handover): the replacement starts in standby - subscribed to the control
//! vectors, the robot link and the state file left alone (the old actuator holds both locks).
//! The old actuator is told `Handover`: at its next tick boundary it stops ticking (no stop
//! sequence: the robot stays where it is), its last command already in the state file,
//! closes the link and exits. The replacement gets `Resume(first seq it owns)`, opens the
//! state file and the link and continues from that command through its own envelope (easing
//! into its profile's limits if they are narrower), so the command stream has no step beyond
//! the velocity limit. The robot sees no frames for the few ticks of the handover; the robot-
//! side watchdog (docs/protocol.md) holds it.
//!
//! The swap is a state machine ([`Swap`]) over a small trait of process operations
//! ([`SwapOps`]): the supervisor's event loop feeds it (`step` on every wake-up: a child exit,
//! telemetry, a timer) and never blocks in it, so other stages' crashes, signals and further
//! requests are handled while a swap runs. A second request during a swap is refused at once
//! ([`Desk`]); the running swap goes on. The unit tests below drive the machine over a script
//! of processes, with no process started.

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::{anyhow, bail, Context, Result};
use x2c_shared::bus::Bus;
use x2c_shared::config::PipelineConfig;
use x2c_shared::msg::{
    fixed_str, read_fixed_str, ControlKind, ControlResponse, Stage, StageState, SwapKind,
    SwapRequest, SwapResponse, Telemetry,
};
use x2c_shared::time::SWAP_REQUEST_TIMEOUT;

use crate::procs::Exit;

/// How long the old process may take to finish its queue after `Drain`.
pub const DRAIN_TIMEOUT: Duration = Duration::from_secs(10);
/// How long to wait for the replacement's first frame before handing over at the old
/// process's last frame instead (an idle pipeline).
pub const FIRST_FRAME_WAIT: Duration = Duration::from_secs(2);
/// How long the replacement actuator may take to open the state file and the link after
/// `Resume` before the swap counts as failed.
pub const TAKEOVER_TIMEOUT: Duration = Duration::from_secs(5);

/// The machine's deadlines (the supervisor's `ready_timeout` and the constants above).
#[derive(Debug, Clone, Copy)]
pub struct Timeouts {
    pub ready: Duration,
    pub first_frame: Duration,
    pub drain: Duration,
    pub takeover: Duration,
}

impl Timeouts {
    pub fn with_ready(ready: Duration) -> Timeouts {
        Timeouts {
            ready,
            first_frame: FIRST_FRAME_WAIT,
            drain: DRAIN_TIMEOUT,
            takeover: TAKEOVER_TIMEOUT,
        }
    }
}

/// What a swap needs of the processes. The supervisor implements it over real children; the
/// tests over a script.
pub trait SwapOps {
    /// Starts a process of `stage` with `config` (`standby`: a replacement that waits for
    /// `Resume`). Returns its pid.
    fn spawn(&mut self, stage: Stage, config: &Path, generation: u32, standby: bool)
        -> Result<u32>;
    /// The newest telemetry of process `pid`.
    fn telemetry(&self, pid: u32) -> Option<Telemetry>;
    /// How process `pid` ended, once it has.
    fn exited(&self, pid: u32) -> Option<Exit>;
    /// One control request to process `pid` of `stage`; `None`: no answer in time.
    fn control(
        &mut self,
        stage: Stage,
        kind: ControlKind,
        pid: u32,
        arg: u64,
    ) -> Result<Option<ControlResponse>>;
    /// Stops process `pid` (SIGTERM, a grace period, SIGKILL) and returns once it is gone.
    fn kill(&mut self, pid: u32);
    /// Removes what dead processes left on the bus (their ports and connections).
    fn reap_dead(&mut self);
}

/// A swap the supervisor accepted: which stage, to what, replacing which process.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Plan {
    pub stage: Stage,
    pub config: PathBuf,
    pub generation: u32,
    pub old_pid: u32,
    /// What the stage ran with before, to bring it back where a swap cannot leave the old
    /// process running (capture, a failed actuator takeover).
    pub previous_config: PathBuf,
    pub previous_generation: u32,
}

/// A swap that succeeded: the supervisor records `config` and `generation` for the stage (a
/// later restart brings back the new one) and answers with `message`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Swapped {
    pub stage: Stage,
    pub config: PathBuf,
    pub generation: u32,
    pub old_pid: u32,
    pub new_pid: u32,
    pub handover_seq: u64,
    pub message: String,
}

impl Swapped {
    pub fn response(&self) -> SwapResponse {
        SwapResponse {
            ok: 1,
            old_pid: self.old_pid,
            new_pid: self.new_pid,
            generation: self.generation,
            handover_seq: self.handover_seq,
            message: fixed_str(&self.message),
        }
    }
}

pub fn refusal(why: &str) -> SwapResponse {
    SwapResponse {
        ok: 0,
        old_pid: 0,
        new_pid: 0,
        generation: 0,
        handover_seq: 0,
        message: fixed_str(why),
    }
}

/// Where a swap is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Phase {
    /// The replacement loads, warms up and subscribes; waiting for it to report ready.
    Starting { deadline: Instant },
    /// Warp/regress: ready; waiting for the first frame it holds (the handover point).
    FirstFrame { deadline: Instant },
    /// The old process was told `Drain(handover)`; waiting until it has handled
    /// `handover - 1` (or has exited).
    Draining { handover: u64, deadline: Instant },
    /// The replacement runs from `handover` on; waiting for the old process to exit.
    Retiring { handover: u64, deadline: Instant },
    /// Actuate: the old actuator accepted `Handover` (its last seq then: `accepted_last`);
    /// waiting for it to stop ticking and exit.
    HandingOver {
        accepted_last: u64,
        deadline: Instant,
    },
    /// Actuate: the replacement got `Resume(first)`; waiting for it to open the state file
    /// and the link (state Running).
    TakingOver { first: u64, deadline: Instant },
    /// The swap failed where the old process cannot keep serving; the previous configuration
    /// is restarting (`restore_pid`), then the swap ends with the error.
    Restoring { deadline: Instant },
}

/// One swap in progress.
#[derive(Debug)]
pub struct Swap {
    plan: Plan,
    timeouts: Timeouts,
    new_pid: Option<u32>,
    restore_pid: Option<u32>,
    phase: Phase,
    /// Set on entering `Restoring`: why the swap failed.
    failure: String,
}

fn ready(t: Option<Telemetry>) -> bool {
    t.is_some_and(|t| t.state != StageState::Starting as u32)
}

/// The first frame a process has handled or holds (`None`: none yet).
fn first_seq(t: Option<Telemetry>) -> Option<u64> {
    t.map(|t| t.first_seq).filter(|&f| f != u64::MAX)
}

impl Swap {
    /// Starts the replacement. Fails at once (nothing changed, the old process serves on) if
    /// it cannot be started.
    pub fn begin(
        plan: Plan,
        timeouts: Timeouts,
        ops: &mut dyn SwapOps,
        now: Instant,
    ) -> Result<Swap> {
        let mut swap = Swap {
            plan,
            timeouts,
            new_pid: None,
            restore_pid: None,
            phase: Phase::Starting {
                deadline: now + timeouts.ready,
            },
            failure: String::new(),
        };
        let p = &swap.plan;
        if p.stage == Stage::Capture {
            // A camera cannot be opened by two processes: stop the old source, then start the
            // new one. Its stream id is new, so consumers start a new sequence.
            ops.kill(p.old_pid);
            ops.reap_dead();
            match ops.spawn(p.stage, &p.config, p.generation, false) {
                Ok(pid) => swap.new_pid = Some(pid),
                Err(e) => {
                    let why = format!(
                        "replacement capture failed: {e:#}; the previous one was restarted"
                    );
                    swap.restore(ops, now, why);
                }
            }
            return Ok(swap);
        }
        let pid = ops
            .spawn(p.stage, &p.config, p.generation, true)
            .map_err(|e| anyhow!("{}", swap.keeps_serving(&format!("{e:#}"), None)))?;
        swap.new_pid = Some(pid);
        Ok(swap)
    }

    pub fn stage(&self) -> Stage {
        self.plan.stage
    }

    pub fn phase(&self) -> Phase {
        self.phase
    }

    /// The processes this swap starts or retires: the supervisor leaves their exits to it.
    pub fn owns(&self, pid: u32) -> bool {
        pid == self.plan.old_pid || Some(pid) == self.new_pid || Some(pid) == self.restore_pid
    }

    fn new_pid(&self) -> u32 {
        self.new_pid.unwrap_or(0)
    }

    /// The stage swapped, its old and its new process, and whether the old one has exited.
    fn sides(&self, ops: &dyn SwapOps) -> (Stage, u32, u32, bool) {
        let old = self.plan.old_pid;
        let gone = ops.exited(old).is_some();
        (self.plan.stage, old, self.new_pid(), gone)
    }

    /// The refusal where the old process keeps serving.
    fn keeps_serving(&self, why: &str, new_pid: Option<u32>) -> String {
        let p = &self.plan;
        let who = match new_pid {
            Some(pid) => format!("replacement {} (pid {pid})", p.stage.as_str()),
            None => format!("replacement {}", p.stage.as_str()),
        };
        if p.stage == Stage::Actuate {
            format!(
                "{who} failed: {why}; pid {} keeps driving the robot",
                p.old_pid
            )
        } else {
            format!("{who} failed: {why}; pid {} keeps serving", p.old_pid)
        }
    }

    /// The replacement failed while the old process still serves: stop it, say why.
    fn refuse(&mut self, ops: &mut dyn SwapOps, why: &str) -> Option<Result<Swapped>> {
        let pid = self.new_pid();
        if ops.exited(pid).is_none() {
            ops.kill(pid);
        }
        ops.reap_dead();
        Some(Err(anyhow!("{}", self.keeps_serving(why, Some(pid)))))
    }

    /// The old process is gone (or going) and the swap failed: bring the previous
    /// configuration back, then end with `why`.
    fn restore(&mut self, ops: &mut dyn SwapOps, now: Instant, why: String) {
        if let Some(pid) = self.new_pid.filter(|&p| ops.exited(p).is_none()) {
            ops.kill(pid);
        }
        ops.reap_dead();
        self.failure = why;
        let p = &self.plan;
        match ops.spawn(p.stage, &p.previous_config, p.previous_generation, false) {
            Ok(pid) => self.restore_pid = Some(pid),
            Err(e) => {
                tracing::warn!(
                    stage = p.stage.as_str(),
                    error = %format!("{e:#}"),
                    "restarting the previous configuration failed"
                );
                self.restore_pid = None;
            }
        }
        self.phase = Phase::Restoring {
            deadline: now + self.timeouts.ready,
        };
    }

    fn swapped(&self, handover_seq: u64, message: String) -> Option<Result<Swapped>> {
        let p = &self.plan;
        Some(Ok(Swapped {
            stage: p.stage,
            config: p.config.clone(),
            generation: p.generation,
            old_pid: p.old_pid,
            new_pid: self.new_pid(),
            handover_seq,
            message,
        }))
    }

    /// Advances the swap as far as what is known now allows. `Some` once it has ended.
    pub fn step(&mut self, ops: &mut dyn SwapOps, now: Instant) -> Option<Result<Swapped>> {
        // One wake-up may allow several transitions (an old process that is already past the
        // handover point): loop until the phase stops changing.
        loop {
            let before = self.phase;
            if let Some(done) = self.transition(ops, now) {
                return Some(done);
            }
            if self.phase == before {
                return None;
            }
        }
    }

    /// One step of the swap: what the current phase waits for, and where it goes next.
    fn transition(&mut self, ops: &mut dyn SwapOps, now: Instant) -> Option<Result<Swapped>> {
        match self.phase {
            Phase::Starting { deadline } => self.starting(ops, now, deadline),
            Phase::FirstFrame { deadline } => self.first_frame(ops, now, deadline),
            Phase::Draining { handover, deadline } => self.draining(ops, now, handover, deadline),
            Phase::Retiring { handover, deadline } => self.retiring(ops, now, handover, deadline),
            Phase::HandingOver {
                accepted_last,
                deadline,
            } => self.handing_over(ops, now, accepted_last, deadline),
            Phase::TakingOver { first, deadline } => self.taking_over(ops, now, first, deadline),
            Phase::Restoring { deadline } => self.restoring(ops, now, deadline),
        }
    }

    /// The replacement is starting: ready moves it on (warp/regress: to its first frame; actuate: to the handover; capture: done), an exit or the ready deadline fails it.
    fn starting(
        &mut self,
        ops: &mut dyn SwapOps,
        now: Instant,
        deadline: Instant,
    ) -> Option<Result<Swapped>> {
        let stage = self.plan.stage;
        let old = self.plan.old_pid;
        let new = self.new_pid();
        if let Some(e) = ops.exited(new) {
            return self.fail_replacement(ops, now, &e.message());
        }
        if ready(ops.telemetry(new)) {
            match stage {
                Stage::Warp | Stage::Regress => {
                    self.phase = Phase::FirstFrame {
                        deadline: now + self.timeouts.first_frame,
                    }
                }
                Stage::Actuate => return self.hand_over(ops, now),
                Stage::Capture => {
                    let msg =
                        format!("swapped capture (break before make): pid {old} -> pid {new}");
                    return self.swapped(0, msg);
                }
            }
        } else if now > deadline {
            let why = format!(
                "{} (pid {new}) did not report ready within {:?}",
                stage.binary(),
                self.timeouts.ready
            );
            return self.fail_replacement(ops, now, &why);
        }
        None
    }

    /// Warp/regress: the replacement is ready; its first frame (or the deadline) sets the handover point.
    fn first_frame(
        &mut self,
        ops: &mut dyn SwapOps,
        now: Instant,
        deadline: Instant,
    ) -> Option<Result<Swapped>> {
        let old = self.plan.old_pid;
        let new = self.new_pid();
        if let Some(e) = ops.exited(new) {
            return self.refuse(ops, &e.message());
        }
        let old_gone = ops.exited(old).is_some();
        let handover = match first_seq(ops.telemetry(new)) {
            Some(first) => first,
            // No frame came: hand over after the old one's last frame, if it had any.
            None if now > deadline || old_gone => ops
                .telemetry(old)
                .filter(|t| first_seq(Some(*t)).is_some())
                .map_or(0, |t| t.last_seq + 1),
            None => return None,
        };
        self.drain(ops, now, handover)
    }

    /// The old process finishes the frames before the handover; then the replacement resumes from it.
    fn draining(
        &mut self,
        ops: &mut dyn SwapOps,
        now: Instant,
        handover: u64,
        deadline: Instant,
    ) -> Option<Result<Swapped>> {
        let stage = self.plan.stage;
        let old = self.plan.old_pid;
        let done = ops
            .telemetry(old)
            .is_some_and(|t| t.first_seq != u64::MAX && t.last_seq + 1 >= handover);
        if done || ops.exited(old).is_some() {
            return self.resume(ops, now, handover, handover);
        }
        if now > deadline {
            tracing::warn!(
                stage = stage.as_str(),
                pid = old,
                drain_ms = self.timeouts.drain.as_millis() as u64,
                "the old process did not finish its frames within the drain timeout; stopping it"
            );
            ops.kill(old);
            return self.resume(ops, now, handover, handover);
        }
        None
    }

    /// The replacement runs; the old process is waited for (and stopped past the deadline).
    fn retiring(
        &mut self,
        ops: &mut dyn SwapOps,
        now: Instant,
        handover: u64,
        deadline: Instant,
    ) -> Option<Result<Swapped>> {
        let (stage, old, new, gone) = self.sides(ops);
        if !gone && now > deadline {
            tracing::warn!(
                stage = stage.as_str(),
                pid = old,
                drain_ms = self.timeouts.drain.as_millis() as u64,
                "the old process did not exit within the drain timeout; stopping it"
            );
            ops.kill(old);
        }
        if gone || now > deadline {
            let msg = format!(
                "swapped {}: pid {old} -> pid {new} at frame {handover} (generation {})",
                stage.as_str(),
                self.plan.generation
            );
            return self.swapped(handover, msg);
        }
        None
    }

    /// Actuate: the old actuator stops ticking and exits; the replacement then gets `Resume` from the first vector it owns.
    fn handing_over(
        &mut self,
        ops: &mut dyn SwapOps,
        now: Instant,
        accepted_last: u64,
        deadline: Instant,
    ) -> Option<Result<Swapped>> {
        let (stage, old, new, gone) = self.sides(ops);
        if !gone && now <= deadline {
            return None;
        }
        if !gone {
            // It still holds the link: stop it (its state file is written every
            // tick, so the replacement still continues from its last command).
            tracing::warn!(
                stage = "actuate",
                pid = old,
                drain_ms = self.timeouts.drain.as_millis() as u64,
                "the old actuator did not hand over within the drain timeout; stopping it"
            );
            ops.kill(old);
        }
        // The first vector the replacement owns: after the old one's last (its final
        // telemetry, else what it said when it accepted).
        let first = match ops.telemetry(old) {
            Some(t) if t.frames_in > 0 => t.last_seq + 1,
            _ if accepted_last > 0 => accepted_last + 1,
            _ => 0,
        };
        match ops.control(stage, ControlKind::Resume, new, first) {
            Ok(Some(r)) if r.ok == 1 => {
                self.phase = Phase::TakingOver {
                    first,
                    deadline: now + self.timeouts.takeover,
                }
            }
            _ => return self.takeover_failed(ops, now, "it did not answer Resume"),
        }
        None
    }

    /// Actuate: the replacement opens the state file and the link; Running ends the swap.
    fn taking_over(
        &mut self,
        ops: &mut dyn SwapOps,
        now: Instant,
        first: u64,
        deadline: Instant,
    ) -> Option<Result<Swapped>> {
        let old = self.plan.old_pid;
        let new = self.new_pid();
        if ops
            .telemetry(new)
            .is_some_and(|t| t.state == StageState::Running as u32)
        {
            let msg = format!(
                "swapped actuate: pid {old} -> pid {new} at control vector {first} (generation {})",
                self.plan.generation
            );
            return self.swapped(first, msg);
        }
        if ops.exited(new).is_some() {
            return self.takeover_failed(ops, now, "it exited while taking over");
        }
        if now > deadline {
            let why = format!("it did not take over within {:?}", self.timeouts.takeover);
            return self.takeover_failed(ops, now, &why);
        }
        None
    }

    /// The swap failed where the old process could not keep serving: the previous configuration restarts, then the swap ends with the error.
    fn restoring(
        &mut self,
        ops: &mut dyn SwapOps,
        now: Instant,
        deadline: Instant,
    ) -> Option<Result<Swapped>> {
        let Some(pid) = self.restore_pid else {
            return Some(Err(anyhow!("{} (failed too)", self.failure)));
        };
        if ready(ops.telemetry(pid)) {
            return Some(Err(anyhow!("{} (ok)", self.failure)));
        }
        if ops.exited(pid).is_some() || now > deadline {
            if ops.exited(pid).is_none() {
                ops.kill(pid);
            }
            return Some(Err(anyhow!("{} (failed too)", self.failure)));
        }
        None
    }

    /// The replacement failed before it took anything over.
    fn fail_replacement(
        &mut self,
        ops: &mut dyn SwapOps,
        now: Instant,
        why: &str,
    ) -> Option<Result<Swapped>> {
        if self.plan.stage == Stage::Capture {
            let why = format!("replacement capture failed: {why}; the previous one was restarted");
            self.restore(ops, now, why);
            return None;
        }
        self.refuse(ops, why)
    }

    fn hand_over(&mut self, ops: &mut dyn SwapOps, now: Instant) -> Option<Result<Swapped>> {
        let old = self.plan.old_pid;
        match ops.control(Stage::Actuate, ControlKind::Handover, old, 0) {
            Ok(Some(r)) if r.ok == 1 => {
                self.phase = Phase::HandingOver {
                    accepted_last: r.last_seq,
                    deadline: now + self.timeouts.drain,
                };
                None
            }
            answer => {
                let pid = self.new_pid();
                ops.kill(pid);
                ops.reap_dead();
                let detail = match answer {
                    Err(e) => format!(" ({e:#})"),
                    _ => String::new(),
                };
                Some(Err(anyhow!(
                    "actuate pid {old} did not accept the handover{detail}; it keeps driving the robot"
                )))
            }
        }
    }

    /// The replacement actuator did not take over, and the old one is gone: bring the old
    /// configuration back (from the same state file) so the robot is driven again.
    fn takeover_failed(
        &mut self,
        ops: &mut dyn SwapOps,
        now: Instant,
        why: &str,
    ) -> Option<Result<Swapped>> {
        let why = format!(
            "replacement actuate (pid {}) failed to take over: {why}; the previous configuration was restarted",
            self.new_pid()
        );
        self.restore(ops, now, why);
        None
    }

    /// Tells the old process `Drain(handover)` and moves on to where the replacement starts.
    fn drain(
        &mut self,
        ops: &mut dyn SwapOps,
        now: Instant,
        handover: u64,
    ) -> Option<Result<Swapped>> {
        let stage = self.plan.stage;
        let old = self.plan.old_pid;
        if ops.exited(old).is_some() {
            // Nothing to drain: the replacement starts where the old one stopped.
            return self.resume(ops, now, handover, handover);
        }
        let answer = match ops.control(stage, ControlKind::Drain, old, handover) {
            Ok(a) => a.filter(|r| r.ok == 1),
            Err(e) => return self.refuse(ops, &format!("telling pid {old} to drain: {e:#}")),
        };
        // Where the replacement starts: if the old process was already at or past F it handles
        // nothing more (it answered between frames and stops), so the replacement can start at
        // once after its last frame; otherwise wait until it has finished F - 1 (it publishes
        // telemetry the moment it does), not until it has exited - its teardown is not on the
        // control stream's critical path.
        let handled_any = first_seq(ops.telemetry(old)).is_some();
        match answer {
            Some(_) if handover == 0 => self.resume(ops, now, 0, 0),
            Some(r) if handled_any && r.last_seq + 1 >= handover => {
                self.resume(ops, now, handover, r.last_seq + 1)
            }
            Some(_) => {
                self.phase = Phase::Draining {
                    handover,
                    deadline: now + self.timeouts.drain,
                };
                None
            }
            None => {
                if ops.exited(old).is_none() {
                    tracing::warn!(
                        stage = stage.as_str(),
                        pid = old,
                        "the old process did not answer Drain; stopping it"
                    );
                    ops.kill(old);
                }
                self.resume(ops, now, handover, handover)
            }
        }
    }

    fn resume(
        &mut self,
        ops: &mut dyn SwapOps,
        now: Instant,
        handover: u64,
        first: u64,
    ) -> Option<Result<Swapped>> {
        let stage = self.plan.stage;
        let new = self.new_pid();
        match ops.control(stage, ControlKind::Resume, new, first) {
            Ok(Some(r)) if r.ok == 1 => {
                self.phase = Phase::Retiring {
                    handover,
                    deadline: now + self.timeouts.drain,
                };
                None
            }
            _ => {
                // The old process is draining or gone: the stage is left without a process,
                // which the supervisor restarts like a crash.
                ops.kill(new);
                ops.reap_dead();
                Some(Err(anyhow!(
                    "replacement {} (pid {new}) did not answer Resume",
                    stage.as_str()
                )))
            }
        }
    }
}

/// At most one swap at a time. `T` is whatever answers the requester (the iceoryx2 request
/// in the supervisor, nothing in the tests).
pub struct Desk<T> {
    active: Option<(Swap, T)>,
}

impl<T> Default for Desk<T> {
    fn default() -> Self {
        Desk { active: None }
    }
}

impl<T> Desk<T> {
    /// The stage being swapped, if any.
    pub fn busy(&self) -> Option<Stage> {
        self.active.as_ref().map(|(s, _)| s.stage())
    }

    pub fn owns(&self, pid: u32) -> bool {
        self.active.as_ref().is_some_and(|(s, _)| s.owns(pid))
    }

    /// A new request. Refused at once while a swap runs (the running one goes on); else
    /// `plan` is made and the swap begun. `Some`: the request is answered now.
    pub fn offer(
        &mut self,
        ticket: T,
        plan: impl FnOnce() -> Result<(Plan, Timeouts)>,
        ops: &mut dyn SwapOps,
        now: Instant,
    ) -> Option<(T, Result<Swapped>)> {
        if let Some(stage) = self.busy() {
            let why = anyhow!("a swap of {} is in progress; try again", stage.as_str());
            return Some((ticket, Err(why)));
        }
        let begun = plan().and_then(|(plan, t)| Swap::begin(plan, t, ops, now));
        match begun {
            Ok(swap) => {
                self.active = Some((swap, ticket));
                self.step(ops, now)
            }
            Err(e) => Some((ticket, Err(e))),
        }
    }

    /// Advances the running swap; `Some` with its result once it has ended.
    pub fn step(&mut self, ops: &mut dyn SwapOps, now: Instant) -> Option<(T, Result<Swapped>)> {
        let (swap, _) = self.active.as_mut()?;
        let done = swap.step(ops, now)?;
        let (_, ticket) = self.active.take()?;
        Some((ticket, done))
    }

    /// Ends the running swap without an answer (the supervisor is stopping).
    pub fn abandon(&mut self) -> Option<T> {
        self.active.take().map(|(_, t)| t)
    }
}

/// Writes `base` with `regress.model` replaced, as `out`: read as a stage reads it (relative
/// paths resolved against `base`'s folder, every rule checked), written typed, checked again.
pub fn config_with_model(base: &Path, model: &Path, out: &Path) -> Result<PathBuf> {
    let text =
        std::fs::read_to_string(base).with_context(|| format!("reading {}", base.display()))?;
    let abs = std::fs::canonicalize(base).unwrap_or_else(|_| base.to_path_buf());
    let mut cfg = PipelineConfig::parse(&text, &abs)?;
    cfg.regress.model = std::path::absolute(model).unwrap_or_else(|_| model.to_path_buf());
    cfg.write(
        out,
        &format!(
            "written by `x2c swap --model`: {} with another model",
            base.display()
        ),
    )?;
    Ok(out.to_path_buf())
}

/// What the request names: the stage and the config it is to run with.
pub fn requested(req: &SwapRequest) -> Result<(Stage, SwapKind, PathBuf)> {
    let stage = Stage::from_index(req.stage).context("unknown stage")?;
    let path = PathBuf::from(read_fixed_str(&req.path));
    let kind = match req.kind {
        k if k == SwapKind::Model as u32 => {
            if stage != Stage::Regress {
                bail!(
                    "--model swaps only regress; use --config for {}",
                    stage.as_str()
                );
            }
            SwapKind::Model
        }
        k if k == SwapKind::Config as u32 => SwapKind::Config,
        k => bail!("unknown swap kind {k}"),
    };
    Ok((stage, kind, path))
}

fn swap_request_of(stage: Stage, kind: SwapKind, path: &Path) -> Result<SwapRequest> {
    let path = std::fs::canonicalize(path).unwrap_or_else(|_| path.to_path_buf());
    let p = path.display().to_string();
    if p.len() >= x2c_shared::msg::SWAP_PATH_LEN {
        bail!("path too long ({} bytes)", p.len());
    }
    Ok(SwapRequest {
        stage: stage as u32,
        kind: kind as u32,
        path: fixed_str(&p),
    })
}

/// Client side on a multi-host set: the supervisor of the stage's host swaps it. A stage on
/// this host (`here`) is asked over this host's bus; one on another host through that host's
/// bridge (`crate::relay::swap`). The path is read on the stage's host: the model file must be
/// there (an absolute path, or one relative to where that host's `x2c up` runs).
pub fn request_on(
    cfg: &x2c_shared::config::PipelineConfig,
    here: &str,
    stage: Stage,
    kind: SwapKind,
    path: &Path,
) -> Result<SwapResponse> {
    let there = cfg
        .host_of(stage)
        .context("the set's config places no stage")?;
    let req = swap_request_of(stage, kind, path)?;
    let r = if there == here {
        let bus = Bus::open_on(
            &cfg.pipeline.name,
            Some(here),
            "x2c-swap",
            x2c_shared::config::DeliveryMode::Lossless,
            Duration::from_secs(1),
        )?;
        bus.swap_request(req, SWAP_REQUEST_TIMEOUT)?
            .with_context(|| format!("no answer from the supervisor of host {here} (is it up?)"))?
    } else {
        crate::relay::swap(cfg, here, req)?
    };
    if r.ok != 1 {
        bail!("swap refused: {}", read_fixed_str(&r.message));
    }
    Ok(r)
}

/// `x2c swap`'s flags.
#[derive(Debug, clap::Args)]
pub struct SwapArgs {
    /// The stage to replace.
    #[arg(value_enum)]
    pub stage: Stage,
    /// A new mapping model for regress.
    #[arg(long, conflicts_with = "new_config")]
    pub model: Option<PathBuf>,
    /// A new pipeline config for the stage (same pipeline name and mode).
    #[arg(long = "config", id = "new_config")]
    pub new_config: Option<PathBuf>,
    /// The running pipeline (default: the new config's, else `demo`).
    #[arg(long)]
    pub pipeline: Option<String>,
    /// A multi-host set: its config (with `[hosts]`). A stage on another host than
    /// `--host` is swapped by that host's supervisor, through its bridge.
    #[arg(long, requires = "host")]
    pub set: Option<PathBuf>,
    /// With --set: the host this machine is.
    #[arg(long)]
    pub host: Option<String>,
}

/// `x2c swap`: asks the running set for a make-before-break swap and prints its answer.
pub fn cli(a: SwapArgs) -> Result<()> {
    let set = match &a.set {
        Some(c) => Some(PipelineConfig::load_on(c, a.host.as_deref())?),
        None => None,
    };
    let (kind, path) = match (a.model, a.new_config.clone()) {
        (Some(m), _) => (SwapKind::Model, m),
        (None, Some(c)) => (SwapKind::Config, c),
        (None, None) => bail!("give --model FILE or --config FILE"),
    };
    let r = match (&set, a.host.as_deref()) {
        (Some(cfg), Some(here)) => request_on(cfg, here, a.stage, kind, &path)?,
        _ => {
            let pipeline = match (a.pipeline, &a.new_config) {
                (Some(p), _) => p,
                (None, Some(c)) => PipelineConfig::load(c)?.pipeline.name,
                (None, None) => "demo".into(),
            };
            x2c_shared::config::validate_pipeline_name(&pipeline)?;
            request(&pipeline, a.stage, kind, &path)?
        }
    };
    crate::report::line(read_fixed_str(&r.message))
}

/// Client side: asks the running `x2c up` of `pipeline` to swap `stage`.
pub fn request(pipeline: &str, stage: Stage, kind: SwapKind, path: &Path) -> Result<SwapResponse> {
    let bus = Bus::open(
        pipeline,
        "x2c-swap",
        x2c_shared::config::DeliveryMode::Lossless,
        Duration::from_secs(1),
    )?;
    let req = swap_request_of(stage, kind, path)?;
    match bus.swap_request(req, SWAP_REQUEST_TIMEOUT)? {
        None => bail!("no answer from the supervisor of pipeline `{pipeline}` (is it up?)"),
        Some(r) if r.ok == 1 => Ok(r),
        Some(r) => bail!("swap refused: {}", read_fixed_str(&r.message)),
    }
}

#[cfg(test)]
mod tests {
    //! The swap machine over a script of processes: nothing is started. Each test plays what
    //! the processes report (telemetry, exits, control answers) and checks what the machine
    //! did to them (spawns, control requests, kills) and how the swap ended.

    use super::*;
    use std::collections::{HashMap, HashSet};

    const OLD: u32 = 100;

    #[derive(Default)]
    struct Script {
        next_pid: u32,
        telemetry: HashMap<u32, Telemetry>,
        exits: HashMap<u32, Exit>,
        /// (stage, config, generation, standby, pid)
        spawned: Vec<(Stage, PathBuf, u32, bool, u32)>,
        fail_spawn: bool,
        /// Control kinds nobody answers.
        silent: HashSet<u32>,
        /// (kind, pid, arg)
        controls: Vec<(ControlKind, u32, u64)>,
        killed: Vec<u32>,
        reaps: u32,
    }

    impl Script {
        fn new(stage: Stage) -> Script {
            let mut s = Script {
                next_pid: 200,
                ..Default::default()
            };
            s.report(OLD, stage, StageState::Running, 0, 41);
            s
        }
        /// Process `pid` reports `state`, having handled frames `first..=last`.
        fn report(&mut self, pid: u32, stage: Stage, state: StageState, first: u64, last: u64) {
            let mut t = Telemetry::new(stage, 0);
            t.pid = pid;
            t.state = state as u32;
            t.first_seq = first;
            t.last_seq = last;
            t.frames_in = if first == u64::MAX {
                0
            } else {
                last.saturating_sub(first) + 1
            };
            self.telemetry.insert(pid, t);
        }
        fn exit(&mut self, pid: u32, code: Option<i32>, last_err: &str) {
            self.exits.insert(
                pid,
                Exit {
                    pid,
                    stage: Stage::Regress,
                    how: "exited".into(),
                    code,
                    last_err: last_err.into(),
                },
            );
        }
    }

    impl SwapOps for Script {
        fn spawn(
            &mut self,
            stage: Stage,
            config: &Path,
            generation: u32,
            standby: bool,
        ) -> Result<u32> {
            if self.fail_spawn {
                bail!("starting x2c-{}: No such file or directory", stage.as_str());
            }
            let pid = self.next_pid;
            self.next_pid += 1;
            self.spawned
                .push((stage, config.to_path_buf(), generation, standby, pid));
            self.report(pid, stage, StageState::Starting, u64::MAX, 0);
            Ok(pid)
        }
        fn telemetry(&self, pid: u32) -> Option<Telemetry> {
            self.telemetry.get(&pid).copied()
        }
        fn exited(&self, pid: u32) -> Option<Exit> {
            self.exits.get(&pid).cloned()
        }
        fn control(
            &mut self,
            _: Stage,
            kind: ControlKind,
            pid: u32,
            arg: u64,
        ) -> Result<Option<ControlResponse>> {
            self.controls.push((kind, pid, arg));
            if self.silent.contains(&(kind as u32)) || self.exits.contains_key(&pid) {
                return Ok(None);
            }
            let last_seq = self.telemetry.get(&pid).map(|t| t.last_seq).unwrap_or(0);
            Ok(Some(ControlResponse {
                ok: 1,
                state: 0,
                pid,
                _reserved: 0,
                last_seq,
            }))
        }
        fn kill(&mut self, pid: u32) {
            self.killed.push(pid);
            self.exit(pid, None, "");
        }
        fn reap_dead(&mut self) {
            self.reaps += 1;
        }
    }

    fn plan(stage: Stage) -> Plan {
        Plan {
            stage,
            config: PathBuf::from("/new.toml"),
            generation: 2,
            old_pid: OLD,
            previous_config: PathBuf::from("/old.toml"),
            previous_generation: 1,
        }
    }

    fn t() -> Timeouts {
        Timeouts {
            ready: Duration::from_secs(60),
            first_frame: Duration::from_secs(2),
            drain: Duration::from_secs(10),
            takeover: Duration::from_secs(5),
        }
    }

    fn begin(ops: &mut Script, stage: Stage, now: Instant) -> Swap {
        Swap::begin(plan(stage), t(), ops, now).unwrap()
    }

    #[test]
    fn make_before_break_hands_over_at_the_replacements_first_frame() {
        let t0 = Instant::now();
        let mut ops = Script::new(Stage::Regress);
        let mut swap = begin(&mut ops, Stage::Regress, t0);
        assert_eq!(
            ops.spawned,
            vec![(Stage::Regress, "/new.toml".into(), 2, true, 200)]
        );
        assert!(swap.step(&mut ops, t0).is_none(), "not ready yet");
        // Ready, holding frame 45; the old one has handled up to 41.
        ops.report(200, Stage::Regress, StageState::Ready, 45, 0);
        assert!(swap.step(&mut ops, t0).is_none());
        assert_eq!(ops.controls, vec![(ControlKind::Drain, OLD, 45)]);
        assert!(matches!(swap.phase(), Phase::Draining { handover: 45, .. }));
        // The old one finishes 44: the replacement resumes at 45 at once, before the old exits.
        ops.report(OLD, Stage::Regress, StageState::Running, 0, 44);
        assert!(swap.step(&mut ops, t0).is_none());
        assert_eq!(ops.controls[1], (ControlKind::Resume, 200, 45));
        assert!(matches!(swap.phase(), Phase::Retiring { handover: 45, .. }));
        ops.exit(OLD, Some(0), "");
        let done = swap.step(&mut ops, t0).unwrap().unwrap();
        assert_eq!(
            (
                done.old_pid,
                done.new_pid,
                done.handover_seq,
                done.generation
            ),
            (OLD, 200, 45, 2)
        );
        assert_eq!(done.config, PathBuf::from("/new.toml"));
        assert!(
            done.message.contains("pid 100 -> pid 200 at frame 45"),
            "{}",
            done.message
        );
        assert!(
            ops.killed.is_empty(),
            "nothing was killed: {:?}",
            ops.killed
        );
    }

    #[test]
    fn an_old_process_already_past_the_handover_point_hands_over_after_its_last_frame() {
        let t0 = Instant::now();
        let mut ops = Script::new(Stage::Warp);
        let mut swap = begin(&mut ops, Stage::Warp, t0);
        ops.report(200, Stage::Warp, StageState::Ready, 45, 0);
        // It had already handled 47 when it got Drain(45).
        ops.report(OLD, Stage::Warp, StageState::Running, 0, 47);
        assert!(swap.step(&mut ops, t0).is_none());
        assert_eq!(
            ops.controls,
            vec![
                (ControlKind::Drain, OLD, 45),
                (ControlKind::Resume, 200, 48)
            ]
        );
    }

    #[test]
    fn a_replacement_that_fails_to_start_leaves_the_old_one_serving() {
        let t0 = Instant::now();
        let mut ops = Script::new(Stage::Regress);
        ops.fail_spawn = true;
        let e = Swap::begin(plan(Stage::Regress), t(), &mut ops, t0).unwrap_err();
        let e = format!("{e:#}");
        assert!(
            e.contains("No such file") && e.contains("pid 100 keeps serving"),
            "{e}"
        );
        assert!(ops.killed.is_empty() && ops.controls.is_empty());
    }

    #[test]
    fn a_replacement_that_exits_before_ready_is_refused_with_its_own_message() {
        let t0 = Instant::now();
        let mut ops = Script::new(Stage::Regress);
        let mut swap = begin(&mut ops, Stage::Regress, t0);
        ops.exit(
            200,
            Some(78),
            "model /m.onnx: expected [N, 30], actual [N, 29]",
        );
        let e = format!("{:#}", swap.step(&mut ops, t0).unwrap().unwrap_err());
        assert!(e.contains("expected [N, 30], actual [N, 29]"), "{e}");
        assert!(
            e.contains("replacement regress (pid 200) failed")
                && e.contains("pid 100 keeps serving"),
            "{e}"
        );
        assert!(
            ops.controls.is_empty(),
            "the old one was never told anything"
        );
        assert!(
            ops.killed.is_empty(),
            "the dead replacement is not killed again"
        );
        assert_eq!(ops.reaps, 1, "what it left on the bus is reaped");
    }

    #[test]
    fn a_replacement_not_ready_in_time_is_stopped() {
        let t0 = Instant::now();
        let mut ops = Script::new(Stage::Regress);
        let mut swap = begin(&mut ops, Stage::Regress, t0);
        assert!(swap.step(&mut ops, t0 + Duration::from_secs(59)).is_none());
        let e = format!(
            "{:#}",
            swap.step(&mut ops, t0 + Duration::from_secs(61))
                .unwrap()
                .unwrap_err()
        );
        assert!(
            e.contains("did not report ready within 60s") && e.contains("pid 100 keeps serving"),
            "{e}"
        );
        assert_eq!(ops.killed, vec![200]);
        assert!(ops.controls.is_empty());
    }

    #[test]
    fn the_old_process_dying_during_drain_hands_over_at_the_drain_point() {
        let t0 = Instant::now();
        let mut ops = Script::new(Stage::Regress);
        let mut swap = begin(&mut ops, Stage::Regress, t0);
        ops.report(200, Stage::Regress, StageState::Ready, 45, 0);
        assert!(swap.step(&mut ops, t0).is_none());
        assert!(matches!(swap.phase(), Phase::Draining { .. }));
        ops.exit(OLD, None, ""); // SIGKILLed at frame 42
        let done = swap.step(&mut ops, t0).unwrap().unwrap();
        assert_eq!(done.handover_seq, 45);
        assert_eq!(
            ops.controls,
            vec![
                (ControlKind::Drain, OLD, 45),
                (ControlKind::Resume, 200, 45)
            ]
        );
        assert!(ops.killed.is_empty());
    }

    #[test]
    fn an_old_process_that_never_drains_is_stopped_at_the_deadline() {
        let t0 = Instant::now();
        let mut ops = Script::new(Stage::Regress);
        let mut swap = begin(&mut ops, Stage::Regress, t0);
        ops.report(200, Stage::Regress, StageState::Ready, 45, 0);
        assert!(swap.step(&mut ops, t0).is_none());
        assert!(swap.step(&mut ops, t0 + Duration::from_secs(9)).is_none());
        let done = swap
            .step(&mut ops, t0 + Duration::from_secs(11))
            .unwrap()
            .unwrap();
        assert_eq!(ops.killed, vec![OLD]);
        assert_eq!(done.handover_seq, 45);
    }

    #[test]
    fn an_idle_pipeline_hands_over_after_the_old_ones_last_frame() {
        let t0 = Instant::now();
        let mut ops = Script::new(Stage::Regress);
        let mut swap = begin(&mut ops, Stage::Regress, t0);
        ops.report(200, Stage::Regress, StageState::Ready, u64::MAX, 0);
        assert!(swap.step(&mut ops, t0).is_none());
        assert!(matches!(swap.phase(), Phase::FirstFrame { .. }));
        // No frame within first_frame: hand over at the old one's last + 1 = 42.
        let _ = swap.step(&mut ops, t0 + Duration::from_secs(3));
        assert_eq!(ops.controls[0], (ControlKind::Drain, OLD, 42));
        assert_eq!(ops.controls[1], (ControlKind::Resume, 200, 42));
    }

    #[test]
    fn an_actuator_that_refuses_the_handover_keeps_driving() {
        let t0 = Instant::now();
        let mut ops = Script::new(Stage::Actuate);
        ops.silent.insert(ControlKind::Handover as u32);
        let mut swap = begin(&mut ops, Stage::Actuate, t0);
        ops.report(200, Stage::Actuate, StageState::Ready, u64::MAX, 0);
        let e = format!("{:#}", swap.step(&mut ops, t0).unwrap().unwrap_err());
        assert!(
            e.contains("actuate pid 100 did not accept the handover; it keeps driving the robot"),
            "{e}"
        );
        assert_eq!(ops.killed, vec![200]);
        assert_eq!(ops.controls, vec![(ControlKind::Handover, OLD, 0)]);
    }

    #[test]
    fn an_actuator_handover_continues_after_the_old_ones_last_vector() {
        let t0 = Instant::now();
        let mut ops = Script::new(Stage::Actuate);
        let mut swap = begin(&mut ops, Stage::Actuate, t0);
        ops.report(200, Stage::Actuate, StageState::Ready, u64::MAX, 0);
        assert!(swap.step(&mut ops, t0).is_none());
        assert!(matches!(
            swap.phase(),
            Phase::HandingOver {
                accepted_last: 41,
                ..
            }
        ));
        ops.report(OLD, Stage::Actuate, StageState::Stopping, 0, 43);
        ops.exit(OLD, Some(0), "");
        assert!(swap.step(&mut ops, t0).is_none());
        assert_eq!(ops.controls[1], (ControlKind::Resume, 200, 44));
        ops.report(200, Stage::Actuate, StageState::Running, 44, 44);
        let done = swap.step(&mut ops, t0).unwrap().unwrap();
        assert_eq!((done.handover_seq, done.new_pid), (44, 200));
        assert!(ops.killed.is_empty());
    }

    #[test]
    fn a_failed_actuator_takeover_brings_the_previous_configuration_back() {
        let t0 = Instant::now();
        let mut ops = Script::new(Stage::Actuate);
        let mut swap = begin(&mut ops, Stage::Actuate, t0);
        ops.report(200, Stage::Actuate, StageState::Ready, u64::MAX, 0);
        assert!(swap.step(&mut ops, t0).is_none());
        ops.exit(OLD, Some(0), "");
        assert!(swap.step(&mut ops, t0).is_none());
        assert!(matches!(swap.phase(), Phase::TakingOver { .. }));
        // The replacement never reaches Running.
        assert!(swap.step(&mut ops, t0 + Duration::from_secs(6)).is_none());
        assert_eq!(ops.killed, vec![200]);
        assert!(matches!(swap.phase(), Phase::Restoring { .. }));
        assert_eq!(
            ops.spawned[1],
            (Stage::Actuate, "/old.toml".into(), 1, false, 201)
        );
        assert!(
            swap.owns(201),
            "the restored process is the swap's until it ends"
        );
        ops.report(201, Stage::Actuate, StageState::Running, u64::MAX, 0);
        let e = format!(
            "{:#}",
            swap.step(&mut ops, t0 + Duration::from_secs(7))
                .unwrap()
                .unwrap_err()
        );
        assert!(
            e.contains("failed to take over: it did not take over within 5s") && e.contains("(ok)"),
            "{e}"
        );
    }

    #[test]
    fn capture_is_swapped_break_before_make_and_restored_if_the_new_one_fails() {
        let t0 = Instant::now();
        let mut ops = Script::new(Stage::Capture);
        let mut swap = begin(&mut ops, Stage::Capture, t0);
        assert_eq!(ops.killed, vec![OLD], "the camera is released first");
        assert!(!ops.spawned[0].3, "not a standby");
        ops.exit(200, Some(1), "camera /dev/video9: no such device");
        assert!(swap.step(&mut ops, t0).is_none());
        assert_eq!(
            ops.spawned[1],
            (Stage::Capture, "/old.toml".into(), 1, false, 201)
        );
        ops.exit(201, Some(1), "camera busy");
        let e = format!("{:#}", swap.step(&mut ops, t0).unwrap().unwrap_err());
        assert!(
            e.contains("no such device") && e.contains("(failed too)"),
            "{e}"
        );
    }

    #[test]
    fn a_second_swap_during_a_swap_is_refused_and_the_first_goes_on() {
        let t0 = Instant::now();
        let mut ops = Script::new(Stage::Regress);
        let mut desk: Desk<&str> = Desk::default();
        let first = desk.offer("first", || Ok((plan(Stage::Regress), t())), &mut ops, t0);
        assert!(first.is_none(), "the first swap is running");
        let mut planned = false;
        let (who, r) = desk
            .offer(
                "second",
                || {
                    planned = true;
                    Ok((plan(Stage::Warp), t()))
                },
                &mut ops,
                t0,
            )
            .unwrap();
        assert_eq!(who, "second");
        let e = format!("{:#}", r.unwrap_err());
        assert!(e.contains("a swap of regress is in progress"), "{e}");
        assert!(!planned, "the second request was not even planned");
        assert_eq!(ops.spawned.len(), 1, "no second replacement started");
        // The first one completes as usual.
        ops.report(200, Stage::Regress, StageState::Ready, 45, 0);
        ops.report(OLD, Stage::Regress, StageState::Running, 0, 44);
        assert!(desk.step(&mut ops, t0).is_none());
        ops.exit(OLD, Some(0), "");
        let (who, r) = desk.step(&mut ops, t0).unwrap();
        assert_eq!(who, "first");
        assert_eq!(r.unwrap().handover_seq, 45);
        assert_eq!(desk.busy(), None);
    }
}
