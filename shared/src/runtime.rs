//! What every stage process shares: its command line, signal handling, frame-id bookkeeping,
//! and the telemetry + control-channel duties it performs between messages.

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use crate::bus::{Bus, BusError, ControlServer, FrameSender, Sender};
use crate::config::{ConfigError, PipelineConfig};
use crate::msg::{fixed_str, ControlKind, ControlResponse, Stage, StageState, Telemetry};
use crate::stats::{LatencyWindow, RateMeter};
use crate::time::{monotonic_ns, TELEMETRY_PERIOD_NS};

/// How long a stage sleeps on its input before it looks at signals and its control channel.
pub const IDLE_WAIT: Duration = Duration::from_millis(50);
/// How long a producer waits for its first consumer at start.
pub const CONNECT_TIMEOUT: Duration = Duration::from_secs(30);

/// Command line shared by all stage binaries.
#[derive(Debug, Clone, clap::Args)]
pub struct StageArgs {
    /// Pipeline config file (TOML).
    #[arg(long)]
    pub config: PathBuf,
    /// Start count the supervisor assigns (shown in telemetry).
    #[arg(long, default_value_t = 0)]
    pub generation: u32,
    /// Start as a swap replacement: connect, warm up and report ready, hold the first input
    /// frame without working on it, and wait for a `Resume` request (see `x2c swap`).
    #[arg(long)]
    pub standby: bool,
    /// The pid of the supervisor that started this stage (`x2c up` passes its own). The
    /// actuator then follows control vectors only from that supervisor's own regress process
    /// (or the supervisor itself, `x2c collect`); without it (a stage run by hand) it follows
    /// any publisher.
    #[arg(long)]
    pub supervisor_pid: Option<u32>,
}

static STOP: AtomicBool = AtomicBool::new(false);
/// Set by a stage that serves `Calibrate` (the warp stage); others answer it with ok = 0.
static CALIBRATE_ACCEPTED: AtomicBool = AtomicBool::new(false);
/// A `Calibrate` request arrived and was not yet taken by the stage loop.
static CALIBRATE: AtomicBool = AtomicBool::new(false);

/// Makes this process accept `ControlKind::Calibrate` on its control channel.
pub fn accept_calibrate() {
    CALIBRATE_ACCEPTED.store(true, Ordering::SeqCst);
}

/// True once per `Calibrate` request received since the last call.
pub fn take_calibrate_request() -> bool {
    CALIBRATE.swap(false, Ordering::SeqCst)
}

extern "C" fn on_signal(_: libc::c_int) {
    STOP.store(true, Ordering::SeqCst);
}

/// Routes SIGINT and SIGTERM to a flag the stage loop polls, so a stop always finishes the
/// message in hand and leaves through normal drops (which release shared memory).
pub fn install_signal_handlers() {
    // SAFETY: the handler only stores to an atomic, which is async-signal-safe.
    unsafe {
        libc::signal(libc::SIGINT, on_signal as *const () as libc::sighandler_t);
        libc::signal(libc::SIGTERM, on_signal as *const () as libc::sighandler_t);
    }
}

/// True once SIGINT or SIGTERM arrived or [`request_stop`] was called.
pub fn stop_requested() -> bool {
    STOP.load(Ordering::SeqCst)
}

/// Asks the stage loop to stop, as a signal does (it finishes the message in hand).
pub fn request_stop() {
    STOP.store(true, Ordering::SeqCst);
}

/// Resident set size of this process in bytes (from /proc/self/statm).
pub fn rss_bytes() -> u64 {
    rss_of("/proc/self/statm")
}

/// RSS of another process, 0 if it is gone.
pub fn rss_of_pid(pid: u32) -> u64 {
    rss_of(&format!("/proc/{pid}/statm"))
}

/// The processes `pid` started that are still its children, from each of its threads'
/// `/proc/<pid>/task/<tid>/children` (the kernel lists a child under the thread that forked
/// it, so one thread's list is not the process's). Empty if `pid` is gone. Why: a bridge's
/// cost and liveness include its frames lane's process (`x2c_bridge::lane`).
pub fn children_of_pid(pid: u32) -> Vec<u32> {
    let Ok(tasks) = std::fs::read_dir(format!("/proc/{pid}/task")) else {
        return Vec::new();
    };
    tasks
        .flatten()
        .flat_map(|t| {
            let text = std::fs::read_to_string(t.path().join("children")).unwrap_or_default();
            text.split_whitespace()
                .filter_map(|p| p.parse::<u32>().ok())
                .collect::<Vec<_>>()
        })
        .collect()
}

fn rss_of(path: &str) -> u64 {
    let Ok(s) = std::fs::read_to_string(path) else {
        return 0;
    };
    let pages: u64 = s
        .split_whitespace()
        .nth(1)
        .and_then(|v| v.parse().ok())
        .unwrap_or(0);
    // SAFETY: sysconf has no preconditions.
    let page = unsafe { libc::sysconf(libc::_SC_PAGESIZE) }.max(4096) as u64;
    pages * page
}

/// What a consumer should do with an incoming frame id.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SeqVerdict {
    /// New; `gap` earlier frames of this stream never arrived.
    New {
        /// Seqs skipped between the newest earlier frame and this one (a stream's first
        /// frame: every seq before it).
        gap: u64,
    },
    /// Already seen (e.g. sent twice during a handover): skip it.
    Duplicate,
    /// Not seen before but older than the newest: during a handover two processes publish
    /// to one service and a consumer may read the replacement's first frame before the old
    /// process's last. It was counted in an earlier `gap`; the caller takes it back.
    Late,
}

/// How far back (frames) [`SeqTracker`] remembers which seqs it has seen.
pub const REORDER_WINDOW: u64 = 64;

/// Tracks `(stream_id, seq)` of one input. For frame inputs it also keeps the frame a
/// standby replacement holds (unprocessed) until it is told to resume.
#[derive(Default)]
pub struct SeqTracker {
    stream_id: u64,
    last: Option<u64>,
    /// Bit k: seq `last - k` was seen (k < [`REORDER_WINDOW`]).
    seen: u64,
    held: Option<crate::bus::FrameSample>,
    resumed: bool,
}

impl SeqTracker {
    /// Classifies frame `(stream_id, seq)` and marks it seen; a new `stream_id` starts over.
    pub fn observe(&mut self, stream_id: u64, seq: u64) -> SeqVerdict {
        let Some(last) = self.last.filter(|_| stream_id == self.stream_id) else {
            self.stream_id = stream_id;
            self.last = Some(seq);
            self.seen = 1;
            return SeqVerdict::New { gap: seq };
        };
        if seq > last {
            let d = seq - last;
            self.seen = if d >= REORDER_WINDOW {
                0
            } else {
                self.seen << d
            } | 1;
            self.last = Some(seq);
            return SeqVerdict::New { gap: d - 1 };
        }
        let k = last - seq;
        if k >= REORDER_WINDOW || self.seen & (1 << k) != 0 {
            return SeqVerdict::Duplicate;
        }
        self.seen |= 1 << k;
        SeqVerdict::Late
    }

    /// Marks every seq of `stream_id` before `first` as seen (a swap replacement: the old
    /// process handled those), without counting them as dropped.
    pub fn skip_before(&mut self, stream_id: u64, first: u64) {
        if first == 0 || (stream_id == self.stream_id && self.last >= Some(first - 1)) {
            return;
        }
        self.stream_id = stream_id;
        self.last = Some(first - 1);
        self.seen = u64::MAX;
    }
}

/// Why a stage could not start ([`StageRuntime::start`]).
#[derive(Debug, thiserror::Error)]
pub enum RuntimeError {
    /// The config file could not be loaded.
    #[error(transparent)]
    Config(#[from] ConfigError),
    /// The bus could not be opened, or a port of it made.
    #[error(transparent)]
    Bus(#[from] BusError),
}

/// A stage's bus connection plus its telemetry and control duties.
pub struct StageRuntime {
    /// The stage this process runs.
    pub stage: Stage,
    /// The pipeline config, with `local_host` set to this stage's host.
    pub config: PipelineConfig,
    /// This process's bus connection (on its host's shared-memory domain).
    pub bus: Bus,
    /// What the stage publishes: the stage loop updates the counters, [`StageRuntime::publish`]
    /// the rates, latencies and memory.
    pub telemetry: Telemetry,
    /// The stage's own compute per message (the last 4096).
    pub compute: LatencyWindow,
    /// Capture to this stage's receipt, per message (the last 4096).
    pub since_capture: LatencyWindow,
    /// `since_capture` minus the upstream stages' compute: transport and waiting (the last 4096).
    pub overhead: LatencyWindow,
    tx: Sender<Telemetry>,
    server: ControlServer,
    last_publish_ns: u64,
    drain_before: Option<u64>,
    standby: bool,
    /// `--supervisor-pid`: the supervisor that started this process, if one did.
    pub supervisor_pid: Option<u32>,
    resume_arg: u64,
    rate_in: RateMeter,
    rate_out: RateMeter,
}

impl StageRuntime {
    /// A sender of frame service `service` that also feeds its recording side channel
    /// (`x2c record`: one copy per frame, only while a recorder is subscribed). Without the
    /// side channel (it could not be opened) the stage runs on, unrecorded.
    pub fn recorded_frame_sender(
        &self,
        service: &str,
        max_bytes: usize,
    ) -> Result<FrameSender, BusError> {
        let mut tx = self.bus.frame_sender(service, max_bytes)?;
        match self.bus.recording_tap(service, max_bytes) {
            Ok(tap) => tx.attach_recording(tap),
            Err(e) => tracing::warn!(
                service = %service,
                error = %e,
                "recording side channel unavailable"
            ),
        }
        Ok(tx)
    }

    /// Starts a stage: installs the signal handlers, loads `args.config`, opens the bus on the
    /// stage's host and publishes its first telemetry (`Starting`).
    pub fn start(stage: Stage, args: &StageArgs) -> Result<StageRuntime, RuntimeError> {
        install_signal_handlers();
        let mut config = PipelineConfig::load(&args.config)?;
        crate::log::record_pipeline(&config.pipeline.name);
        let host = config.host_of(stage).map(str::to_string);
        config.local_host = host.clone();
        let bus = Bus::open_on(
            &config.pipeline.name,
            host.as_deref(),
            stage.binary(),
            config.pipeline.mode,
            Duration::from_millis(config.pipeline.block_timeout_ms),
        )?;
        let tx = bus.telemetry_sender(stage)?;
        let server = bus.control_server(stage)?;
        let mut rt = StageRuntime {
            stage,
            config,
            bus,
            telemetry: Telemetry {
                host: crate::msg::fixed_str(host.as_deref().unwrap_or("")),
                ..Telemetry::new(stage, args.generation)
            },
            compute: LatencyWindow::new(4096),
            since_capture: LatencyWindow::new(4096),
            overhead: LatencyWindow::new(4096),
            tx,
            server,
            last_publish_ns: 0,
            drain_before: None,
            standby: args.standby,
            supervisor_pid: args.supervisor_pid,
            resume_arg: 0,
            rate_in: RateMeter::default(),
            rate_out: RateMeter::default(),
        };
        rt.publish()?;
        Ok(rt)
    }

    /// Sets the reported life-cycle state; a change is published at once.
    pub fn set_state(&mut self, s: StageState) {
        if self.telemetry.state != s as u32 {
            self.telemetry.state = s as u32;
            let _ = self.publish();
        }
    }

    /// Sets the model id reported in telemetry (cut to [`crate::msg::MODEL_ID_LEN`] bytes).
    pub fn set_model_id(&mut self, id: &str) {
        self.telemetry.model_id = fixed_str(id);
    }

    /// Publishes telemetry now.
    pub fn publish(&mut self) -> Result<(), BusError> {
        let now = monotonic_ns();
        let t = &mut self.telemetry;
        t.published_ns = now;
        t.rate_in_hz = self.rate_in.rate_hz(t.frames_in, now);
        t.rate_out_hz = self.rate_out.rate_hz(t.frames_out, now);
        t.compute = self.compute.summary();
        t.since_capture = self.since_capture.summary();
        t.overhead = self.overhead.summary();
        t.rss_bytes = rss_bytes();
        self.last_publish_ns = now;
        self.tx.send(*t)
    }

    /// Between messages: publish telemetry when due and answer control requests.
    /// Returns true when the stage should stop.
    pub fn housekeeping(&mut self) -> bool {
        self.housekeeping_with(|_| false)
    }

    /// [`StageRuntime::housekeeping`] for a stage with requests of its own (the actuator's
    /// e-stop and reset): `extra` is asked about every request kind the runtime does not
    /// handle itself and returns whether it accepted it.
    pub fn housekeeping_with(
        &mut self,
        mut extra: impl FnMut(&crate::msg::ControlRequest) -> bool,
    ) -> bool {
        if monotonic_ns().saturating_sub(self.last_publish_ns) >= TELEMETRY_PERIOD_NS {
            if let Err(e) = self.publish() {
                tracing::warn!(error = %e, "telemetry not published");
            }
        }
        let state = self.telemetry.state;
        let last_seq = self.telemetry.last_seq;
        let handled_any = self.telemetry.first_seq != u64::MAX;
        let me = std::process::id();
        let mut drain = None;
        let mut resume = None;
        let _ = self.server.serve(|req| {
            if req.target_pid != 0 && req.target_pid != me {
                // Addressed to the other process of this stage (during a swap).
                return ControlResponse {
                    ok: 0,
                    state,
                    pid: me,
                    _reserved: 0,
                    last_seq,
                };
            }
            let ok = match req.kind {
                k if k == ControlKind::Ping as u32 => true,
                k if k == ControlKind::Stop as u32 => {
                    request_stop();
                    true
                }
                k if k == ControlKind::Calibrate as u32 => {
                    let accepted = CALIBRATE_ACCEPTED.load(Ordering::SeqCst);
                    if accepted {
                        CALIBRATE.store(true, Ordering::SeqCst);
                    }
                    accepted
                }
                k if k == ControlKind::Drain as u32 => {
                    drain = Some(req.arg);
                    true
                }
                k if k == ControlKind::Resume as u32 => {
                    resume = Some(req.arg);
                    true
                }
                _ => extra(req),
            };
            ControlResponse {
                ok: ok as u32,
                state,
                pid: std::process::id(),
                _reserved: 0,
                last_seq,
            }
        });
        if let Some(arg) = resume {
            self.standby = false;
            self.resume_arg = arg;
        }
        if let Some(before) = drain {
            self.drain_before = Some(before);
            // Nothing left to hand over: the replacement already has every frame from `before`.
            if before == 0 || (handled_any && last_seq + 1 >= before) {
                request_stop();
            }
        }
        stop_requested()
    }

    /// True while a swap replacement waits for `Resume`.
    pub fn in_standby(&self) -> bool {
        self.standby
    }

    /// The argument of the `Resume` that ended standby (the actuator: its first seq).
    pub fn resume_arg(&self) -> u64 {
        self.resume_arg
    }

    /// The handover point set by a `Drain` request: frames from this seq on belong to the
    /// replacement.
    pub fn drain_before(&self) -> Option<u64> {
        self.drain_before
    }

    /// Notes that frame `seq` was handled (first-seq bookkeeping and the drain rule).
    pub fn note_handled(&mut self, stream_id: u64, seq: u64) {
        if self.telemetry.first_seq == u64::MAX || self.telemetry.first_seq > seq {
            self.telemetry.first_seq = seq;
        }
        self.telemetry.stream_id = stream_id;
        self.telemetry.last_seq = seq;
        if self.drain_before.is_some_and(|f| seq + 1 >= f) {
            // Tell the supervisor at once: it resumes the replacement on this.
            let _ = self.publish();
            request_stop();
        }
    }

    /// Records the per-message numbers from the frame's stage times.
    pub fn record_times(&mut self, capture_ns: u64, stages: &[crate::msg::StageTimes; 4]) {
        let me = &stages[self.stage.index()];
        self.compute.record_ns(me.compute_ns());
        let since = me.recv_ns.saturating_sub(capture_ns);
        self.since_capture.record_ns(since);
        let upstream: u64 = stages[..self.stage.index()]
            .iter()
            .map(|s| s.compute_ns())
            .sum();
        self.overhead.record_ns(since.saturating_sub(upstream));
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn children_of_pid_lists_a_child_from_another_thread_and_nothing_of_a_gone_pid() {
        // Spawned from a thread of its own that stays alive while we look: the kernel lists
        // the child under that thread only (a thread that ends hands its children on).
        let (tx, rx) = std::sync::mpsc::channel();
        let (done_tx, done_rx) = std::sync::mpsc::channel::<()>();
        let spawner = std::thread::spawn(move || {
            let _ = tx.send(std::process::Command::new("sleep").arg("30").spawn());
            let _ = done_rx.recv();
        });
        let mut child = rx
            .recv()
            .expect("the spawning thread")
            .expect("sleep starts");
        let me = std::process::id();
        assert!(children_of_pid(me).contains(&child.id()));
        let _ = child.kill();
        let _ = child.wait();
        drop(done_tx);
        let _ = spawner.join();
        assert!(!children_of_pid(me).contains(&child.id()));
        assert!(children_of_pid(child.id()).is_empty());
    }

    #[test]
    fn seq_tracker_counts_gaps_and_duplicates() {
        let mut t = SeqTracker::default();
        assert_eq!(t.observe(7, 0), SeqVerdict::New { gap: 0 });
        assert_eq!(t.observe(7, 1), SeqVerdict::New { gap: 0 });
        assert_eq!(t.observe(7, 4), SeqVerdict::New { gap: 2 });
        assert_eq!(t.observe(7, 4), SeqVerdict::Duplicate);
        // Out of order (a handover): new once, then a duplicate.
        assert_eq!(t.observe(7, 2), SeqVerdict::Late);
        assert_eq!(t.observe(7, 2), SeqVerdict::Duplicate);
        assert_eq!(t.observe(7, 1), SeqVerdict::Duplicate);
        // Beyond the window nothing is known: treated as seen.
        assert_eq!(t.observe(7, 100), SeqVerdict::New { gap: 95 });
        assert_eq!(t.observe(7, 3), SeqVerdict::Duplicate);
        // A new stream (capture restarted) starts over; frames before its first are gaps.
        assert_eq!(t.observe(8, 3), SeqVerdict::New { gap: 3 });
    }

    #[test]
    fn rss_is_reported() {
        assert!(rss_bytes() > 0);
        assert_eq!(rss_of_pid(u32::MAX - 1), 0);
    }
}

/// Parses a stage's command line: [`StageArgs`] (`--config FILE`, `--generation N`, `--standby`,
/// `--supervisor-pid PID`; the supervisor passes them, a user rarely does).
#[derive(Debug, clap::Parser)]
#[command(about = "An x2c pipeline stage (normally started by `x2c up`)")]
pub struct StageCli {
    /// The options every stage takes.
    #[command(flatten)]
    pub args: StageArgs,
}

/// Waits for the first consumer of a producer while still answering signals and the control
/// channel. Returns false if the stage was asked to stop first.
pub fn wait_for_consumer(rt: &mut StageRuntime, mut connected: impl FnMut() -> bool) -> bool {
    let start = std::time::Instant::now();
    let mut report = crate::ratelimit::Every::new(Duration::from_secs(10));
    while !connected() {
        if rt.housekeeping() {
            return false;
        }
        if start.elapsed() > CONNECT_TIMEOUT && report.allow().is_some() {
            tracing::warn!(
                waited_s = start.elapsed().as_secs_f64().round() as u64,
                "still waiting for a consumer"
            );
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    true
}

/// Takes what is queued on a frame input, in the configured delivery mode, and hands each new
/// frame to `handle` (in place, still in shared memory) with its receipt time.
///
/// Lossless: every frame, in order. Realtime: only the newest queued frame; the skipped ones
/// show up as a sequence gap and are counted in `dropped`. Frames already seen are skipped.
/// Returns true once a frame flagged last was handled.
pub fn drain_frames<E: From<BusError>>(
    rt: &mut StageRuntime,
    rx: &crate::bus::FrameReceiver,
    seq: &mut SeqTracker,
    mut handle: impl FnMut(&mut StageRuntime, &crate::bus::FrameSample, u64) -> Result<(), E>,
) -> Result<bool, E> {
    let mut none = None;
    drain_frames_holding(rt, rx, seq, &mut none, |rt, s, recv_ns| {
        handle(rt, s, recv_ns).map(|()| false)
    })
}

/// [`drain_frames`], where `handle` may ask (by returning true) to keep the frame it was
/// given: it is left in `hold`, still in shared memory, for work that must wait until the
/// stage would otherwise sleep (regress's preview thumbnail, made after the actuator has run).
/// `hold` is released when the drain starts; within one drain the newest kept frame stays.
pub fn drain_frames_holding<E: From<BusError>>(
    rt: &mut StageRuntime,
    rx: &crate::bus::FrameReceiver,
    seq: &mut SeqTracker,
    hold: &mut Option<crate::bus::FrameSample>,
    mut handle: impl FnMut(&mut StageRuntime, &crate::bus::FrameSample, u64) -> Result<bool, E>,
) -> Result<bool, E> {
    *hold = None;
    let realtime = rt.bus.mode() == crate::config::DeliveryMode::Realtime;
    let mut saw_last = false;
    if rt.in_standby() {
        // A replacement: show the supervisor the first frame it will own, touch nothing.
        if seq.held.is_none() {
            if let Some(sample) = rx.try_recv()? {
                rt.telemetry.frames_in += 1;
                rt.telemetry.first_seq = sample.user_header().seq;
                seq.held = Some(sample);
                let _ = rt.publish();
            }
        }
        return Ok(false);
    }
    if !seq.resumed {
        seq.resumed = true;
        // A replacement told where the old process stopped: frames before that are done.
        if let Some(h) = seq.held.as_ref().map(|s| *s.user_header()) {
            seq.skip_before(h.stream_id, rt.resume_arg());
        }
    }
    if let Some(sample) = seq.held.take() {
        saw_last |= handle_one(rt, seq, sample, monotonic_ns(), hold, &mut handle)?;
    }
    let mut pending: Option<crate::bus::FrameSample> = None;
    loop {
        if stop_requested() {
            break;
        }
        // A frame kept in this drain (lossless only: realtime keeps `pending` instead) and the
        // next one are two borrowed samples, `bus::limits::FRAME_BORROWED`.
        let next = rx.try_recv()?;
        let Some(sample) = next else { break };
        let recv_ns = monotonic_ns();
        rt.telemetry.frames_in += 1;
        if realtime {
            // Keep only the newest; the previous one is released (and counted as a gap).
            pending = Some(sample);
            continue;
        }
        saw_last |= handle_one(rt, seq, sample, recv_ns, hold, &mut handle)?;
    }
    if let Some(sample) = pending {
        saw_last |= handle_one(rt, seq, sample, monotonic_ns(), hold, &mut handle)?;
    }
    Ok(saw_last)
}

fn handle_one<E>(
    rt: &mut StageRuntime,
    seq: &mut SeqTracker,
    sample: crate::bus::FrameSample,
    recv_ns: u64,
    hold: &mut Option<crate::bus::FrameSample>,
    handle: &mut impl FnMut(&mut StageRuntime, &crate::bus::FrameSample, u64) -> Result<bool, E>,
) -> Result<bool, E> {
    let h = *sample.user_header();
    if rt.drain_before().is_some_and(|f| h.seq >= f) {
        // Handed over: the replacement handles this one.
        request_stop();
        return Ok(false);
    }
    match seq.observe(h.stream_id, h.seq) {
        SeqVerdict::Duplicate => return Ok(false),
        SeqVerdict::New { gap } => rt.telemetry.dropped += gap,
        SeqVerdict::Late => rt.telemetry.dropped = rt.telemetry.dropped.saturating_sub(1),
    }
    let keep = handle(rt, &sample, recv_ns)?;
    rt.note_handled(h.stream_id, h.seq);
    if keep {
        *hold = Some(sample);
    }
    Ok(h.is_last())
}
