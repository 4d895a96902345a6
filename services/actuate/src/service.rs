//! The live actuate stage: control vectors from the bus, the tick loop on the monotonic clock,
//! frames to the robot link, the JSONL log of received vectors, telemetry and the control
//! channel (stop, e-stop, reset).

use std::io::Write;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

use anyhow::{Context, Result};
use x2c_shared::bus::Receiver;
use x2c_shared::config::PipelineConfig;
use x2c_shared::frame_id::FrameId;
use x2c_shared::msg::{
    hops_ns, read_fixed_str, ControlKind, ControlMsg, Stage, StageState, StageTimes,
};
use x2c_shared::runtime::{stop_requested, SeqTracker, SeqVerdict, StageRuntime};
use x2c_shared::schema::names;
use x2c_shared::time::monotonic_ns;

use crate::envelope::{Envelope, EnvelopeConfig, Event, StartState, TickOut};
use crate::gate::{InputRules, Sample, Verdict};
use crate::link::writer::{LinkWriter, Sink};
use crate::link::LinkSpec;
use crate::profile::Profile;
use crate::state::StateFile;
use crate::status::StatusPublisher;
use crate::ticker::{self, Flow, Io, LoopConfig, MonotonicClock};

/// Spin window under SCHED_FIFO: covers the kernel's wake-up latency.
pub const DEFAULT_RT_SPIN: Duration = Duration::from_micros(100);

/// One line of the JSONL log, written for every control vector received.
#[derive(Debug, serde::Serialize, serde::Deserialize)]
pub struct LogLine {
    pub stream_id: u64,
    pub seq: u64,
    pub model_id: String,
    /// When the actuator received the vector (CLOCK_MONOTONIC ns; gaps in the control
    /// stream are measured from it).
    #[serde(default)]
    pub recv_ns: u64,
    /// Capture -> actuator receipt.
    pub latency_us: u64,
    /// `latency_us` minus the upstream stages' own compute.
    pub overhead_us: u64,
    /// The overhead hop by hop: capture -> warp, warp -> regress, regress -> actuate
    /// (`msg::hops_ns`).
    #[serde(default)]
    pub hops_us: [u64; 3],
    /// How late the tick that consumed this vector woke after its deadline: the live tick
    /// loop's punctuality, sampled at the input rate.
    #[serde(default)]
    pub tick_late_us: u64,
    /// False when a newer vector arrived before the same tick (the newest is commanded).
    pub commanded: bool,
    /// Bit i: control i was outside its safety range and was clamped.
    pub clamped: u32,
    /// Bit i: control i was invalid and kept its previous target (all bits: the whole vector
    /// was rejected for its time stamp).
    pub held: u32,
    /// The command of the tick that consumed this vector, canonical order.
    pub command: Vec<f32>,
    /// Closed-loop error (`truth.rs`): the vector as received, canonical order.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub received: Option<Vec<f32>>,
    /// Closed-loop error: the frame's ground truth, when its source publishes one.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub truth: Option<Vec<f32>>,
}

/// Everything the actuator reads from the `[actuate]` section.
#[derive(Debug, Clone)]
pub struct Settings {
    pub profile: Profile,
    pub envelope: EnvelopeConfig,
    pub link: LinkSpec,
    pub state_file: PathBuf,
    /// The old default place of the state file, moved to `state_file` on start.
    pub legacy_state_file: Option<PathBuf>,
    pub log: PathBuf,
    pub stop_ease_ns: u64,
    /// Spin window before each deadline; `None` = 100 us if SCHED_FIFO was granted, else 0.
    pub spin: Option<Duration>,
    pub rt_priority: Option<i32>,
}

impl Settings {
    pub fn from_config(cfg: &PipelineConfig) -> Result<Settings> {
        let a = &cfg.actuate;
        let profile = Profile::load_or_default(a.profile.as_deref())?;
        let link = LinkSpec::parse(a.link.as_deref().unwrap_or("sim"), &cfg.base_dir())?;
        Ok(Settings {
            profile,
            envelope: EnvelopeConfig {
                rate_hz: a.rate_hz,
                input: InputRules {
                    stale_timeout_ns: a.stale_timeout_ms * 1_000_000,
                    max_age_ns: a.max_input_age_ms * 1_000_000,
                    future_margin_ns: a.future_margin_ms * 1_000_000,
                },
                smoothing_ms: a.smoothing_ms,
            },
            link,
            state_file: cfg.actuate_state_file(),
            legacy_state_file: cfg.legacy_actuate_state_file(),
            log: cfg.actuate_log(),
            stop_ease_ns: a.stop_ease_ms * 1_000_000,
            spin: a.spin_us.map(Duration::from_micros),
            rt_priority: a.rt_priority,
        })
    }
}

/// A state file at the old default place (the runtime directory) and none at the new one:
/// moved, so an upgrade keeps a latched e-stop and the robot's last command. A failure leaves
/// it where it was and is logged (the actuator then starts from whatever the new place holds).
fn move_legacy_state(old: &std::path::Path, new: &std::path::Path) {
    if new.exists() || !old.exists() {
        return;
    }
    let moved = new
        .parent()
        .map_or(Ok(()), std::fs::create_dir_all)
        .and_then(|()| std::fs::copy(old, new))
        .and_then(|_| std::fs::remove_file(old));
    match moved {
        Ok(()) => tracing::info!(from = %old.display(), to = %new.display(), "state file moved"),
        Err(e) => {
            tracing::warn!(
                from = %old.display(),
                to = %new.display(),
                error = %e,
                "state file not moved"
            )
        }
    }
}

/// Opens the state file and decides where the envelope starts; says which on stderr.
///
/// `taking_over`: a swap replacement, started after the old actuator wrote its final command
/// and released the file: that command is where the robot is, so it is taken even when it was
/// written under another profile (the envelope then eases into this profile's limits).
pub fn open_state(
    path: &std::path::Path,
    profile: &Profile,
    taking_over: bool,
) -> Result<(StateFile, StartState, &'static str)> {
    let fp = profile.fingerprint();
    let (sf, persisted) = StateFile::open(path, fp)?;
    let (start, how) = match persisted {
        Some(p) if taking_over => {
            tracing::info!(
                age_ms = (p.age_s * 1000.0).round() as i64,
                other_profile =
                    (p.profile_fingerprint != fp).then_some("easing into this profile's limits"),
                estop = p
                    .start
                    .estop
                    .then_some("E-STOP LATCHED: holding until reset"),
                "taking over from the previous actuator's last command"
            );
            (p.start, "handover")
        }
        Some(p) if p.profile_fingerprint == fp => {
            tracing::info!(
                path = %path.display(),
                age_s = (p.age_s * 10.0).round() / 10.0,
                estop = p.start.estop.then_some("E-STOP LATCHED: holding until reset"),
                "resuming from the persisted command"
            );
            (p.start, "resumed")
        }
        Some(_) => {
            tracing::warn!(
                path = %path.display(),
                "the state file was written under another robot profile: cold start from neutral"
            );
            (StartState::neutral(profile), "cold")
        }
        None => {
            tracing::info!(path = %path.display(), "no persisted state: cold start from neutral");
            (StartState::neutral(profile), "cold")
        }
    };
    Ok((sf, start, how))
}

fn write_line(out: &mut impl Write, value: &impl serde::Serialize) -> Result<()> {
    serde_json::to_writer(&mut *out, value)?;
    out.write_all(b"\n")?;
    Ok(())
}

struct Meta {
    stream_id: u64,
    seq: u64,
    capture_ns: u64,
    recv_ns: u64,
    stages: [StageTimes; 4],
    model_id: String,
    last: bool,
    /// The received values (for the closed-loop error in the log).
    values: [f32; x2c_shared::NUM_CONTROLS],
}

/// The bus side of the loop.
struct LiveIo<'a> {
    rt: &'a mut StageRuntime,
    rx: Receiver<ControlMsg>,
    log: std::io::BufWriter<std::fs::File>,
    seq: SeqTracker,
    pending: Vec<(Event, Option<Meta>)>,
    batch: Vec<Option<Meta>>,
    stop: bool,
    /// A `Handover` request: end at this tick boundary without the stop sequence.
    handover: bool,
    error: Option<anyhow::Error>,
    /// Failed writes of the JSONL log (reported as the log's own state, `ACT_LOG_FAILED`).
    log_errors: u64,
    status: StatusPublisher,
    /// The log line a second ([`crate::second`]).
    second: crate::second::SecondLog,
    /// The link's counters (also the status publisher's), for that line.
    link_stats: std::sync::Arc<crate::link::writer::LinkStats>,
    /// Ground truth for the log (closed-loop error); never read by the safety path.
    truth: Option<crate::truth::Truth>,
    /// The per-tick command stream (twin, recorder, collector); `None` if it could not be
    /// opened (logged once: the robot does not depend on it).
    ticks: Option<crate::ticks::TickPublisher>,
    /// The newest vector a command followed.
    followed: Option<crate::ticks::Followed>,
    /// Who may drive the robot ([`x2c_shared::admit`]).
    admission: x2c_shared::admit::Admission,
}

impl LiveIo<'_> {
    fn drain(&mut self) {
        loop {
            let msg = match self.rx.try_recv_from() {
                Ok(Some((m, origin))) => {
                    if !self.admission.admits(&origin) {
                        self.rt.telemetry.foreign += 1;
                        continue;
                    }
                    m
                }
                Ok(None) => break,
                Err(e) => {
                    self.rt.telemetry.errors += 1;
                    tracing::warn!(error = %e, "receiving control vectors failed");
                    break;
                }
            };
            let recv_ns = monotonic_ns();
            self.rt.telemetry.frames_in += 1;
            match self.seq.observe(msg.stream_id, msg.seq) {
                SeqVerdict::Duplicate => continue,
                SeqVerdict::New { gap } => self.rt.telemetry.dropped += gap,
                // Logged like any vector; the gate refuses its older stamp as a command.
                SeqVerdict::Late => {
                    self.rt.telemetry.dropped = self.rt.telemetry.dropped.saturating_sub(1)
                }
            }
            let (event, meta) = meta_of(&msg, recv_ns);
            self.pending.push((event, Some(meta)));
        }
    }

    /// Telemetry and the control channel; e-stop and reset become events of the next tick.
    fn serve(&mut self) {
        let mut requests = Vec::new();
        let mut handover = false;
        let stop = self.rt.housekeeping_with(|req| match req.kind {
            k if k == ControlKind::Handover as u32 => {
                handover = true;
                true
            }
            k if k == ControlKind::EStop as u32 => {
                requests.push(Event::EStop);
                true
            }
            k if k == ControlKind::Reset as u32 => {
                requests.push(Event::Reset);
                true
            }
            _ => false,
        });
        for e in requests {
            tracing::info!(
                "{}",
                if e == Event::EStop {
                    "E-STOP latched: holding the current command"
                } else {
                    "e-stop reset"
                }
            );
            self.pending.push((e, None));
        }
        if handover && !self.handover {
            tracing::info!("handing over: final state at this tick, then the link is released");
            self.handover = true;
        }
        self.stop |= stop;
    }

    /// Counts and logs the vectors a tick consumed. The counters (telemetry, the control path's
    /// view) never depend on the log: a log that cannot be written (a full disk) loses its
    /// lines, reports the first error, and the counting goes on.
    fn log_batch(&mut self, out: &TickOut, consumed: &[(Event, Option<Verdict>)]) -> Result<()> {
        let mut log_err: Option<anyhow::Error> = None;
        let newest = consumed.iter().rposition(|(e, v)| {
            matches!(e, Event::Sample(_)) && v.is_some_and(|v| v.rejected.is_none())
        });
        let command: Vec<f32> = out.command.iter().map(|&v| v as f32).collect();
        let mut finished = false;
        for (k, ((_, verdict), meta)) in consumed.iter().zip(self.batch.drain(..)).enumerate() {
            let Some(m) = meta else { continue };
            let verdict = verdict.unwrap_or_default();
            let mut stages = m.stages;
            stages[Stage::Actuate.index()] = StageTimes {
                recv_ns: m.recv_ns,
                done_ns: m.recv_ns,
            };
            self.rt.record_times(m.capture_ns, &stages);
            let latency = m.recv_ns.saturating_sub(m.capture_ns);
            let upstream: u64 = m.stages[..Stage::Actuate.index()]
                .iter()
                .map(StageTimes::compute_ns)
                .sum();
            let commanded = Some(k) == newest;
            if commanded {
                self.followed = Some(crate::ticks::Followed {
                    id: FrameId::new(m.stream_id, m.seq),
                    capture_ns: m.capture_ns,
                });
            }
            let truth = self
                .truth
                .as_mut()
                .and_then(|t| t.take(FrameId::new(m.stream_id, m.seq)));
            let written = write_line(
                &mut self.log,
                &LogLine {
                    stream_id: m.stream_id,
                    seq: m.seq,
                    model_id: m.model_id,
                    recv_ns: m.recv_ns,
                    latency_us: latency / 1000,
                    overhead_us: latency.saturating_sub(upstream) / 1000,
                    hops_us: hops_ns(&stages).map(|h| h / 1000),
                    tick_late_us: out.woke_ns.saturating_sub(out.t_ns) / 1000,
                    commanded,
                    clamped: verdict.clamped,
                    held: verdict.held,
                    command: command.clone(),
                    received: Some(m.values.to_vec()),
                    truth: truth.map(|t| t.to_vec()),
                },
            );
            if let Err(e) = written {
                log_err.get_or_insert(e);
            }
            self.rt.telemetry.stream_id = m.stream_id;
            self.rt.telemetry.last_seq = m.seq;
            if commanded {
                self.rt.telemetry.frames_out += 1;
            }
            finished |= m.last;
        }
        let late = self.truth.as_mut().map(|t| t.late()).unwrap_or_default();
        for (id, v) in &late {
            if let Err(e) = write_line(&mut self.log, &crate::truth::late_line(*id, v)) {
                log_err.get_or_insert(e);
            }
        }
        if !consumed.is_empty() || !late.is_empty() {
            if let Err(e) = self.log.flush() {
                log_err.get_or_insert(e.into());
            }
        }
        if !consumed.is_empty() && self.rt.telemetry.state == StageState::Ready as u32 {
            self.rt.set_state(StageState::Running);
        }
        if finished {
            self.rt.set_state(StageState::Finished);
        }
        match log_err {
            Some(e) => Err(e),
            None => Ok(()),
        }
    }
}

impl Io for LiveIo<'_> {
    fn idle(&mut self, until_ns: u64) {
        loop {
            let now = monotonic_ns();
            if now >= until_ns || self.stop || self.handover {
                return;
            }
            // Listens up to the tick's own precise wait (`idle_margin_ns` before the deadline):
            // a vector that arrives meanwhile is stamped and queued at once.
            self.rx.wait_until_ns(until_ns.min(now + 50_000_000));
            self.drain();
            self.serve();
        }
    }

    fn take(&mut self, _now_ns: u64, out: &mut Vec<Event>) {
        self.drain();
        for (e, meta) in self.pending.drain(..) {
            out.push(e);
            self.batch.push(meta);
        }
    }

    fn after_tick(
        &mut self,
        _env: &Envelope,
        out: &TickOut,
        consumed: &[(Event, Option<Verdict>)],
    ) -> Flow {
        // Every control vector this tick took (one line each in the log), followed or not: the
        // tick stream's running count, so a recorder knows which vectors no tick shows.
        let taken = self.batch.iter().filter(|m| m.is_some()).count() as u64;
        if let Some(t) = self.ticks.as_mut() {
            let took: Vec<crate::ticks::Taken> = consumed
                .iter()
                .zip(&self.batch)
                .filter_map(|((e, _), meta)| match (e, meta) {
                    (Event::Sample(_), Some(m)) => Some(crate::ticks::Taken::Vector {
                        id: FrameId::new(m.stream_id, m.seq),
                        capture_ns: m.capture_ns,
                        recv_ns: m.recv_ns,
                    }),
                    (Event::EStop, _) => Some(crate::ticks::Taken::EStop),
                    (Event::Reset, _) => Some(crate::ticks::Taken::Reset),
                    _ => None,
                })
                .collect();
            t.arrivals(out, &took);
        }
        if let Err(e) = self.log_batch(out, consumed) {
            // The log is not the robot: report once, keep the robot's frames flowing.
            if self.error.is_none() {
                tracing::warn!(error = %format!("{e:#}"), "writing the log failed");
            }
            self.rt.telemetry.errors += 1;
            self.log_errors += 1;
            self.error = Some(e);
        }
        self.status.update(out, consumed, self.log_errors);
        self.second.tick(out, consumed, &self.link_stats);
        if let Some(t) = self.ticks.as_mut() {
            if !t.publish(out, self.followed, taken) {
                self.rt.telemetry.errors += 1;
            }
        }
        self.serve();
        if self.handover {
            // This tick's command is already in the state file (the loop records it before
            // asking): the replacement continues from exactly this frame.
            Flow::Finish
        } else if self.stop || stop_requested() {
            Flow::Stop
        } else {
            Flow::Continue
        }
    }
}

/// Most control vectors a standby replacement holds for its start (the newest win).
const STANDBY_HOLD: usize = 256;

/// What a swap replacement saw while it waited in standby.
struct Standby {
    /// Control vectors that arrived, with their receipt time, oldest first.
    held: std::collections::VecDeque<(ControlMsg, u64)>,
    /// An e-stop asked for while waiting: latched at the start.
    estop: bool,
}

/// A swap replacement (`--standby`): subscribed to the control vectors, the link and the state
/// file untouched (the running actuator holds both) until `Resume`. Returns `None` if asked to
/// stop first.
fn wait_in_standby(rt: &mut StageRuntime, rx: &Receiver<ControlMsg>) -> Result<Option<Standby>> {
    rt.set_state(StageState::Ready);
    let mut admission = x2c_shared::admit::Admission::new(
        rt.supervisor_pid,
        x2c_shared::admit::controls_publisher(&rt.config),
    );
    let mut sb = Standby {
        held: Default::default(),
        estop: false,
    };
    while rt.in_standby() {
        let mut estop = false;
        if rt.housekeeping_with(|req| {
            // Accept (answer ok to) e-stop requests only, whatever else arrives with them.
            let is_estop = req.kind == ControlKind::EStop as u32;
            estop |= is_estop;
            is_estop
        }) {
            return Ok(None);
        }
        if estop && !sb.estop {
            tracing::warn!("E-STOP asked for in standby: latched at the start");
            sb.estop = true;
        }
        rx.wait(Duration::from_millis(5));
        while let Some((m, origin)) = rx.try_recv_from()? {
            if !admission.admits(&origin) {
                rt.telemetry.foreign += 1;
                continue;
            }
            sb.held.push_back((m, monotonic_ns()));
            if sb.held.len() > STANDBY_HOLD {
                sb.held.pop_front();
            }
        }
    }
    // Vectors before the old actuator's last + 1 were its to command.
    let first = rt.resume_arg();
    sb.held.retain(|(m, _)| m.seq >= first);
    Ok(Some(sb))
}

fn meta_of(msg: &ControlMsg, recv_ns: u64) -> (Event, Meta) {
    let sample = Sample {
        arrival_ns: recv_ns,
        capture_ns: msg.capture_ns,
        values: std::array::from_fn(|i| msg.values[i] as f64),
        valid_mask: msg.valid_mask,
    };
    let meta = Meta {
        stream_id: msg.stream_id,
        seq: msg.seq,
        capture_ns: msg.capture_ns,
        recv_ns,
        stages: msg.stages,
        model_id: read_fixed_str(&msg.model_id),
        last: msg.is_last(),
        values: msg.values,
    };
    (Event::Sample(sample), meta)
}

/// Runs the actuate stage until stopped; ends with the stop sequence (ease to neutral within
/// the limits, then close the link) unless an e-stop is latched.
pub fn run(rt: &mut StageRuntime) -> Result<()> {
    let s = Settings::from_config(&rt.config)?;
    s.link.check_rate(s.envelope.rate_hz)?;
    let profile = Arc::new(s.profile.clone());
    // Subscribed before anything else: a swap replacement must see every vector from the
    // moment it reports ready.
    let names_svc = rt.bus.names().clone();
    let rx = rt.bus.receiver::<ControlMsg>(&names_svc.controls())?;
    let truth = crate::truth::Truth::open(rt);
    let standby = if rt.in_standby() {
        match wait_in_standby(rt, &rx)? {
            Some(sb) => Some(sb),
            None => return Ok(()), // stopped before it took over: the robot was never its
        }
    } else {
        None
    };
    if let Some(old) = &s.legacy_state_file {
        move_legacy_state(old, &s.state_file);
    }
    let (mut state, mut start, how) = open_state(&s.state_file, &profile, standby.is_some())?;
    if standby.as_ref().is_some_and(|sb| sb.estop) {
        start.estop = true;
    }
    // Before the link thread starts, so it inherits the policy.
    let spin = scheduling(&s);
    let writer = LinkWriter::for_spec(&s.link, &profile)
        .with_context(|| format!("link {}", s.link.describe()))?;
    let log = open_log(
        &s,
        &StartEvent {
            how,
            estop: start.estop,
            profile: &profile.name,
            generation: rt.telemetry.generation,
            took_over: standby.is_some(),
        },
    )?;
    // A replacement says Running once it holds the state file and the link: the supervisor
    // waits for that to call the swap done.
    rt.set_state(if standby.is_some() {
        StageState::Running
    } else {
        StageState::Ready
    });
    let mut env = if standby.is_some() {
        Envelope::taking_over((*profile).clone(), s.envelope, start)
    } else {
        Envelope::new((*profile).clone(), s.envelope, start)
    };
    // What the replacement received in standby and the old actuator did not command.
    let (pending, seq) = held_events(standby.map(|sb| sb.held).unwrap_or_default());
    let link_stats = writer.stats.clone();
    let status = StatusPublisher::new(
        rt,
        &profile,
        writer.stats.clone(),
        &s.link.describe(),
        how == "cold",
    );
    let rt_ticks = tick_stream(rt, s.envelope.rate_hz);
    let mut sinks = vec![Sink::Threaded(writer)];
    let mut clock = MonotonicClock::new(spin);
    let cfg = loop_config(&s);
    let supervisor_pid = rt.supervisor_pid;
    let controls_publisher = x2c_shared::admit::controls_publisher(&rt.config);
    let mut io = LiveIo {
        rt,
        rx,
        log,
        seq,
        pending,
        batch: Vec::new(),
        stop: false,
        handover: false,
        error: None,
        log_errors: 0,
        status,
        second: crate::second::SecondLog::default(),
        link_stats,
        truth,
        ticks: rt_ticks,
        followed: None,
        admission: x2c_shared::admit::Admission::new(supervisor_pid, controls_publisher),
    };
    let report = ticker::run(
        &mut env,
        &mut clock,
        &mut io,
        &mut sinks,
        Some(&mut state),
        cfg,
    );
    finish(io, report, &env, sinks, state)
}

/// SCHED_FIFO for the tick loop if the config asks (not fatal: without it ticks jitter more
/// under load, but every limit still holds, they use the nominal dt); the clock's spin.
fn scheduling(s: &Settings) -> Duration {
    let mut realtime = false;
    if let Some(prio) = s.rt_priority {
        match ticker::set_realtime(prio) {
            Ok(()) => {
                realtime = true;
                tracing::info!(priority = prio, "tick loop under SCHED_FIFO");
            }
            Err(e) => tracing::warn!(
                priority = prio,
                error = %e,
                "SCHED_FIFO refused; normal scheduling"
            ),
        }
    }
    // At normal priority spinning makes the tail worse (BENCHMARKS.md): spin only under FIFO.
    s.spin.unwrap_or(if realtime {
        DEFAULT_RT_SPIN
    } else {
        Duration::ZERO
    })
}

/// The JSONL log (appended to, or begun anew), its first line `start` written and flushed.
fn open_log(s: &Settings, ev: &StartEvent) -> Result<std::io::BufWriter<std::fs::File>> {
    // A swap replacement or a restart continues the set's log; a fresh start begins a new one.
    let append = ev.took_over || ev.generation > 0;
    if let Some(dir) = s.log.parent() {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    let file = std::fs::OpenOptions::new()
        .create(true)
        .write(true)
        .append(append)
        .truncate(!append)
        .open(&s.log)
        .with_context(|| format!("actuate log {}", s.log.display()))?;
    let mut log = std::io::BufWriter::new(file);
    let start = serde_json::json!({
        "event": "start",
        "controls": names().collect::<Vec<_>>(),
        "start": ev.how,
        "estop": ev.estop,
        "profile": ev.profile,
        "link": s.link.describe(),
        "rate_hz": s.envelope.rate_hz,
        "generation": ev.generation,
    });
    write_line(&mut log, &start)?;
    log.flush()?;
    Ok(log)
}

/// The tick loop's timing from the settings.
fn loop_config(s: &Settings) -> LoopConfig {
    LoopConfig {
        rate_hz: s.envelope.rate_hz,
        start_ns: None,
        stop_ease_ns: s.stop_ease_ns,
        // Input is listened for (`Receiver::wait_until_ns`, an hrtimer) up to 50 us before the
        // deadline; the clock's own wait (and spin, under SCHED_FIFO) takes the rest. A vector
        // that arrives in those 50 us waits for the tick's `take`, at most that long.
        idle_margin_ns: 50_000,
    }
}

/// What the log's first line says about this start.
struct StartEvent<'a> {
    /// How the state was opened ("cold", "warm", ...).
    how: &'a str,
    estop: bool,
    profile: &'a str,
    generation: u32,
    /// A swap replacement taking over from a running actuator.
    took_over: bool,
}

/// The per-tick command stream; the loop runs without it (and says so) when it cannot open.
fn tick_stream(rt: &StageRuntime, rate_hz: f64) -> Option<crate::ticks::TickPublisher> {
    match crate::ticks::TickPublisher::open(&rt.bus, rate_hz) {
        Ok(tx) => Some(tx),
        Err(e) => {
            tracing::warn!(error = %e, "per-tick command stream unavailable");
            None
        }
    }
}

/// The vectors a replacement held in standby, as tick events (duplicates dropped), and the
/// sequence tracker that saw them.
fn held_events(
    held: impl IntoIterator<Item = (ControlMsg, u64)>,
) -> (Vec<(Event, Option<Meta>)>, SeqTracker) {
    let mut pending = Vec::new();
    let mut seq = SeqTracker::default();
    for (m, recv_ns) in held {
        if seq.observe(m.stream_id, m.seq) != SeqVerdict::Duplicate {
            let (event, meta) = meta_of(&m, recv_ns);
            pending.push((event, Some(meta)));
        }
    }
    (pending, seq)
}

/// After the tick loop: the last part-second's line; on a handover, the link and the state
/// file released and `handover` logged; on a stop, `stop` logged (and a warning if the robot
/// did not reach neutral), the link closed, the final telemetry published.
fn finish(
    io: LiveIo<'_>,
    report: ticker::LoopReport,
    env: &Envelope,
    sinks: Vec<Sink>,
    state: StateFile,
) -> Result<()> {
    let LiveIo {
        rt,
        mut log,
        handover,
        second,
        link_stats,
        ..
    } = io;
    if let Some(t) = &report.last {
        second.finish(t, &link_stats);
    }
    let last = report.last.map(|t| t.command.to_vec()).unwrap_or_default();
    if handover {
        // The final state is on disk (recorded with the last tick); release the link (its
        // frames flushed, its exclusive lock dropped) and the state file, then tell.
        for sink in sinks {
            let _ = sink.close(Duration::from_secs(1));
        }
        drop(state);
        write_line(
            &mut log,
            &serde_json::json!({
                "event": "handover",
                "command": last,
                "estop": env.estopped(),
                "ticks": report.ticks,
                "missed_ticks": report.missed,
            }),
        )?;
        log.flush()?;
        rt.set_state(StageState::Finished);
        tracing::info!(ticks = report.ticks, "handed over");
        return Ok(());
    }
    rt.set_state(StageState::Stopping);
    write_line(
        &mut log,
        &serde_json::json!({
            "event": "stop",
            "command": last,
            "reached_neutral": report.reached_neutral,
            "estop": env.estopped(),
            "ticks": report.ticks,
            "missed_ticks": report.missed,
        }),
    )?;
    log.flush()?;
    if !report.reached_neutral {
        tracing::warn!(
            reason = if env.estopped() {
                "e-stop latched"
            } else {
                "stop sequence timed out"
            },
            "stopped without reaching neutral"
        );
    }
    for sink in sinks {
        let _ = sink.close(Duration::from_secs(1));
    }
    rt.publish()?;
    Ok(())
}
