//! The session recorder's two threads (see the module above): the reader on the bus, the writer
//! on the file.

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::sync::Arc;
use std::time::Duration;

use anyhow::{bail, Context, Result};
use crossbeam_channel::{Receiver, Sender};
use x2c_session::{SessionClock, SessionWriter, Topic};
use x2c_shared::bus::{Bus, FrameReceiver};
use x2c_shared::config::DeliveryMode;
use x2c_shared::msg::{
    ActuatorTelemetry, ArrivalMsg, ControlMsg, EventDedup, EventMsg, FrameHeader, GroundTruthMsg,
    PixelFormat, Stage, Telemetry, TickMsg,
};
use x2c_shared::time::monotonic_ns;

use super::{SessionReport, QUEUE_BYTES};
use crate::record::RecordOptions;

/// One message on its way from the reader to the writer (or the live server).
pub(super) enum Item {
    Image {
        topic: Topic,
        header: FrameHeader,
        pixels: Vec<u8>,
        log_ns: u64,
    },
    Control(ControlMsg, u64),
    Tick(TickMsg, u64),
    Arrival(ArrivalMsg, u64),
    Truth(GroundTruthMsg, u64),
    Telemetry(Telemetry, u64),
    Actuator(ActuatorTelemetry, u64),
    Event(EventMsg, u64),
}

/// What the reader counts while it runs (read by the recorder's owner and, at the end, the
/// writer's end record).
#[derive(Default)]
pub(super) struct Progress {
    ticks_seen: AtomicU64,
    /// A tick followed a vector: the robot has had input (for `until_stale_ms`, which counts
    /// from then: an actuator is stale from its start until the first vector comes).
    input_seen: AtomicBool,
    /// The input has been stale for `until_stale_ms` after some input: the recording is done.
    done: AtomicBool,
    queued_bytes: AtomicUsize,
}

/// A session recording in progress: `start` it, poll [`SessionRecorder::done`], `finish` it.
pub struct SessionRecorder {
    stop: Arc<AtomicBool>,
    progress: Arc<Progress>,
    done_rx: Receiver<()>,
    reader: Option<std::thread::JoinHandle<Result<()>>>,
    writer: Option<std::thread::JoinHandle<Result<SessionReport>>>,
}

/// The reader's counts, handed to the writer for the end record.
#[derive(Default)]
struct Counts {
    dropped: BTreeMap<String, u64>,
    lost: BTreeMap<String, u64>,
}

/// The longest `start` waits for the reader to subscribe.
const START_LIMIT: Duration = Duration::from_secs(30);

impl SessionRecorder {
    /// Subscribes to every channel of `o.pipeline` (on `o.host`) and starts writing `path`.
    /// Returns once the reader is subscribed: what is published from then on is recorded.
    pub fn start(o: &RecordOptions, path: &Path) -> Result<SessionRecorder> {
        let clock = SessionClock::start();
        let mut meta = BTreeMap::from([
            ("pipeline".to_string(), o.pipeline.clone()),
            (
                "x2c_version".to_string(),
                env!("CARGO_PKG_VERSION").to_string(),
            ),
        ]);
        if let Some(h) = &o.host {
            meta.insert("host".into(), h.clone());
        }
        let file = SessionWriter::create(path, clock, &meta)?;
        let stop = Arc::new(AtomicBool::new(false));
        let progress = Arc::new(Progress::default());
        let (items_tx, items_rx) = crossbeam_channel::unbounded::<Item>();
        let (counts_tx, counts_rx) = crossbeam_channel::bounded::<Counts>(1);
        let (ready_tx, ready_rx) = crossbeam_channel::bounded::<Result<()>>(1);
        let (done_tx, done_rx) = crossbeam_channel::bounded::<()>(1);
        let reader = {
            let (pipeline, host) = (o.pipeline.clone(), o.host.clone());
            let (stop, progress) = (stop.clone(), progress.clone());
            let until_stale_ms = o.until_stale_ms;
            std::thread::Builder::new()
                .name("session-reader".into())
                .spawn(move || {
                    behind_the_set("session reader", false);
                    let r =
                        Reading::open(&pipeline, host.as_deref(), until_stale_ms, true, progress);
                    let mut r = match r {
                        Ok(r) => r,
                        Err(e) => {
                            let _ = ready_tx.send(Err(anyhow::anyhow!("{e:#}")));
                            return Err(e);
                        }
                    };
                    let _ = ready_tx.send(Ok(()));
                    r.run(&items_tx, &stop, &done_tx);
                    drop(items_tx);
                    let _ = counts_tx.send(r.counts());
                    Ok(())
                })
                .context("starting the session reader")?
        };
        let writer = {
            let progress = progress.clone();
            let path = path.to_path_buf();
            std::thread::Builder::new()
                .name("session-writer".into())
                .spawn(move || write(file, &path, &items_rx, &counts_rx, &progress))
                .context("starting the session writer")?
        };
        let rec = SessionRecorder {
            stop,
            progress,
            done_rx,
            reader: Some(reader),
            writer: Some(writer),
        };
        match ready_rx.recv_timeout(START_LIMIT) {
            Ok(Ok(())) => Ok(rec),
            Ok(Err(e)) => Err(e.context("the session reader")),
            Err(_) => bail!("the session reader did not subscribe within {START_LIMIT:?}"),
        }
    }

    /// Waits up to `wait` for the recording to be done by itself (the input stale for
    /// `until_stale_ms`); true once it is.
    pub fn done(&self, wait: Duration) -> bool {
        if self.progress.done.load(Ordering::Relaxed) {
            return true;
        }
        matches!(self.done_rx.recv_timeout(wait), Ok(()))
            || self.progress.done.load(Ordering::Relaxed)
    }

    /// Ticks the reader has seen (0: the set is not up, or not on this host).
    pub fn ticks_seen(&self) -> u64 {
        self.progress.ticks_seen.load(Ordering::Relaxed)
    }

    /// Stops reading, writes what is queued, the end record, the summary and the indexes.
    pub fn finish(mut self) -> Result<SessionReport> {
        self.stop.store(true, Ordering::Relaxed);
        let read = self.reader.take().map(|t| t.join());
        let written = self.writer.take().map(|t| t.join());
        match read {
            Some(Ok(Err(e))) => return Err(e.context("the session reader")),
            Some(Err(_)) => bail!("the session reader panicked"),
            _ => {}
        }
        match written {
            Some(Ok(r)) => r,
            Some(Err(_)) => bail!("the session writer panicked"),
            None => bail!("the session writer is gone"),
        }
    }
}

impl Drop for SessionRecorder {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.reader.take() {
            let _ = t.join();
        }
        if let Some(t) = self.writer.take() {
            let _ = t.join();
        }
    }
}

/// Ids seen per key (a stream, an actuator process), to count what a side channel overwrote.
#[derive(Default)]
struct Gaps(HashMap<u64, u64>);

impl Gaps {
    /// Ids skipped between the last one seen for `key` and `id`.
    fn skipped(&mut self, key: u64, id: u64) -> u64 {
        match self.0.insert(key, id) {
            Some(last) if id > last + 1 => id - last - 1,
            _ => 0,
        }
    }
}

/// The reader's ports and state (on its own thread: iceoryx2 ports stay where they were made).
pub(super) struct Reading {
    _bus: Bus,
    ticks: x2c_shared::bus::Receiver<TickMsg>,
    /// The recording side channels of the frames; None when frames are not wanted (the live
    /// view without `--frames`): then nothing is subscribed there, and no stage copies a frame.
    camera: Option<FrameReceiver>,
    warped: Option<FrameReceiver>,
    controls: x2c_shared::bus::Receiver<ControlMsg>,
    arrivals: x2c_shared::bus::Receiver<ArrivalMsg>,
    truth: x2c_shared::bus::Receiver<GroundTruthMsg>,
    telemetry: Vec<x2c_shared::bus::Receiver<Telemetry>>,
    actuator: x2c_shared::bus::Receiver<ActuatorTelemetry>,
    events: x2c_shared::bus::Receiver<EventMsg>,
    dedup: EventDedup,
    gaps: HashMap<Topic, Gaps>,
    counts: Counts,
    until_stale_ms: Option<u64>,
    stale_since_ns: Option<u64>,
    progress: Arc<Progress>,
}

impl Reading {
    pub(super) fn open(
        pipeline: &str,
        host: Option<&str>,
        until_stale_ms: Option<u64>,
        frames: bool,
        progress: Arc<Progress>,
    ) -> Result<Reading> {
        let bus = Bus::open_on(
            pipeline,
            host,
            &format!("x2c-session-{}", std::process::id()),
            DeliveryMode::Realtime,
            Duration::from_millis(10),
        )?;
        let names = bus.names().clone();
        let telemetry = Stage::ALL
            .iter()
            .map(|&s| bus.telemetry_receiver(s))
            .collect::<Result<Vec<_>, _>>()?;
        Ok(Reading {
            ticks: bus.tick_receiver()?,
            camera: frames
                .then(|| bus.recording_receiver(&names.frames()))
                .transpose()?,
            warped: frames
                .then(|| bus.recording_receiver(&names.warped()))
                .transpose()?,
            controls: bus.message_tap_receiver::<ControlMsg>(&names.controls())?,
            arrivals: bus.message_tap_receiver::<ArrivalMsg>(&names.arrivals())?,
            truth: bus.advisory_receiver::<GroundTruthMsg>(&names.truth())?,
            telemetry,
            actuator: bus.actuator_telemetry_receiver()?,
            events: bus.event_receiver()?,
            _bus: bus,
            dedup: EventDedup::default(),
            gaps: HashMap::new(),
            counts: Counts::default(),
            until_stale_ms,
            stale_since_ns: None,
            progress,
        })
    }

    fn counts(&self) -> Counts {
        Counts {
            dropped: self.counts.dropped.clone(),
            lost: self.counts.lost.clone(),
        }
    }

    fn lose(&mut self, topic: Topic, key: u64, id: u64) {
        let n = self.gaps.entry(topic).or_default().skipped(key, id);
        if n > 0 {
            *self.counts.lost.entry(topic.name()).or_default() += n;
        }
    }

    /// Wakes on every tick (the actuator's 50 Hz is the reader's clock; 10 ms at most without
    /// one) and drains every channel, until `stop` or the input has been stale long enough.
    pub(super) fn run(&mut self, tx: &Sender<Item>, stop: &AtomicBool, done: &Sender<()>) {
        while !stop.load(Ordering::Relaxed) {
            self.ticks.wait(Duration::from_millis(10));
            // Frames and vectors first: a tick that follows a vector comes after it.
            self.frames(Topic::CaptureFrames, tx);
            self.frames(Topic::WarpedFrames, tx);
            while let Ok(Some(c)) = self.controls.try_recv() {
                self.lose(Topic::Controls, c.stream_id, c.seq);
                let _ = tx.send(Item::Control(c, monotonic_ns()));
            }
            // Before the ticks too: a tick's arrivals are copied before the tick is published.
            while let Ok(Some(a)) = self.arrivals.try_recv() {
                let _ = tx.send(Item::Arrival(a, monotonic_ns()));
            }
            while let Ok(Some(t)) = self.truth.try_recv() {
                let _ = tx.send(Item::Truth(t, monotonic_ns()));
            }
            let mut finished = false;
            while let Ok(Some(t)) = self.ticks.try_recv() {
                self.lose(Topic::Ticks, u64::from(t.pid), t.tick);
                self.progress.ticks_seen.fetch_add(1, Ordering::Relaxed);
                finished |= self.stale_enough(&t);
                let _ = tx.send(Item::Tick(t, monotonic_ns()));
            }
            for rx in &self.telemetry {
                while let Ok(Some(t)) = rx.try_recv() {
                    let _ = tx.send(Item::Telemetry(t, monotonic_ns()));
                }
            }
            while let Ok(Some(t)) = self.actuator.try_recv() {
                let _ = tx.send(Item::Actuator(t, monotonic_ns()));
            }
            while let Ok(Some(e)) = self.events.try_recv() {
                if self.dedup.fresh(&e) {
                    let _ = tx.send(Item::Event(e, monotonic_ns()));
                }
            }
            if finished {
                self.progress.done.store(true, Ordering::Relaxed);
                let _ = done.try_send(());
                return;
            }
        }
    }

    /// True once the input has been stale `until_stale_ms` after some input.
    fn stale_enough(&mut self, t: &TickMsg) -> bool {
        if t.source().is_some() {
            self.progress.input_seen.store(true, Ordering::Relaxed);
        }
        if !t.stale() {
            self.stale_since_ns = None;
            return false;
        }
        let since = *self.stale_since_ns.get_or_insert(t.t_ns);
        self.until_stale_ms.is_some_and(|ms| {
            self.progress.input_seen.load(Ordering::Relaxed) && t.t_ns >= since + ms * 1_000_000
        })
    }

    fn frames(&mut self, topic: Topic, tx: &Sender<Item>) {
        loop {
            let rx = match topic {
                Topic::CaptureFrames => self.camera.as_ref(),
                _ => self.warped.as_ref(),
            };
            let Some(Ok(Some(sample))) = rx.map(FrameReceiver::try_recv) else {
                return;
            };
            let h = *sample.user_header();
            let log_ns = monotonic_ns();
            if PixelFormat::from_u32(h.pixel_format) != Some(PixelFormat::Rgb8) {
                continue;
            }
            let len = h.payload_len().min(sample.payload().len());
            let queued = self.progress.queued_bytes.load(Ordering::Relaxed);
            if queued + len > QUEUE_BYTES {
                drop(sample);
                *self.counts.dropped.entry(topic.name()).or_default() += 1;
                self.lose(topic, h.stream_id, h.seq);
                continue;
            }
            // The one copy the recorder makes of a frame: out of shared memory, so the sample
            // goes back at once and the writer may take its time.
            let pixels = sample.payload()[..len].to_vec();
            drop(sample);
            self.lose(topic, h.stream_id, h.seq);
            self.progress.queued_bytes.fetch_add(len, Ordering::Relaxed);
            let _ = tx.send(Item::Image {
                topic,
                header: h,
                pixels,
                log_ns,
            });
        }
    }
}

/// Puts the calling thread behind every process of the set, so that recording never takes a
/// core a stage wants: `idle` (the writer: JSON, base64, zstd) as `SCHED_IDLE`, which runs only
/// on a core nothing else wants and which any waking stage preempts at once (what it then
/// cannot keep up with is dropped and counted, never waited for); otherwise (the reader, which
/// must empty the side channels before they overflow) nice 10. Where the kernel refuses
/// `SCHED_IDLE`, nice 10. Linux: `0` names the calling thread, not the process.
fn behind_the_set(thread: &str, idle: bool) {
    let param = libc::sched_param { sched_priority: 0 };
    // SAFETY: plain system calls on this thread's own scheduling; a failure changes nothing.
    if idle && unsafe { libc::sched_setscheduler(0, libc::SCHED_IDLE, &param) } == 0 {
        return;
    }
    // SAFETY: as above.
    if unsafe { libc::setpriority(libc::PRIO_PROCESS, 0, 10) } != 0 {
        tracing::debug!(thread, "could not lower the recording thread's priority");
    }
}

/// The writer thread: behind the set (`SCHED_IDLE`), every item into the file; at the end the
/// `x2c.recording` record (what the reader counted, the channels never seen) and the summary.
fn write(
    mut file: SessionWriter,
    path: &Path,
    items: &Receiver<Item>,
    counts: &Receiver<Counts>,
    progress: &Progress,
) -> Result<SessionReport> {
    behind_the_set("session writer", true);
    let clock = file.clock();
    let mut buf = Vec::with_capacity(1 << 20);
    let mut failed: Option<anyhow::Error> = None;
    for item in items.iter() {
        if failed.is_some() {
            if let Item::Image { pixels, .. } = &item {
                progress
                    .queued_bytes
                    .fetch_sub(pixels.len(), Ordering::Relaxed);
            }
            continue; // keep draining, so the reader never waits on a dead writer
        }
        if let Err(e) = write_item(&mut file, &clock, &mut buf, item, progress) {
            failed = Some(e);
        }
    }
    let counts = counts
        .recv_timeout(Duration::from_secs(5))
        .unwrap_or_default();
    if let Some(e) = failed {
        return Err(e.context(format!("writing {}", path.display())));
    }
    let messages: BTreeMap<String, u64> =
        file.counts().iter().map(|(t, n)| (t.name(), *n)).collect();
    let not_seen: Vec<String> = Topic::all()
        .into_iter()
        .map(Topic::name)
        .filter(|n| !messages.contains_key(n))
        .collect();
    let mut end = BTreeMap::new();
    for (k, m) in [("dropped", &counts.dropped), ("lost", &counts.lost)] {
        for (topic, n) in m {
            end.insert(format!("{k}:{topic}"), n.to_string());
        }
    }
    end.insert(
        "dropped_total".into(),
        counts.dropped.values().sum::<u64>().to_string(),
    );
    end.insert(
        "lost_total".into(),
        counts.lost.values().sum::<u64>().to_string(),
    );
    end.insert("not_seen".into(), not_seen.join(","));
    end.insert("end_wall_ns".into(), clock.now().to_string());
    file.finish(&end)?;
    let bytes = std::fs::metadata(path).map(|m| m.len()).unwrap_or(0);
    Ok(SessionReport {
        path: PathBuf::from(path),
        bytes,
        messages,
        dropped: counts.dropped,
        lost: counts.lost,
        not_seen,
    })
}

fn write_item(
    file: &mut SessionWriter,
    clock: &SessionClock,
    buf: &mut Vec<u8>,
    item: Item,
    progress: &Progress,
) -> Result<()> {
    let (topic, log_ns, publish_ns) = encode_item(clock, buf, item, progress);
    file.write(topic, log_ns, publish_ns, buf)?;
    Ok(())
}

/// An item as its channel's JSON, into `buf`: (topic, log time, publish time), both monotonic.
pub(super) fn encode_item(
    clock: &SessionClock,
    buf: &mut Vec<u8>,
    item: Item,
    progress: &Progress,
) -> (Topic, u64, u64) {
    use x2c_session::encode;
    fn json(buf: &mut Vec<u8>, v: serde_json::Value) {
        buf.clear();
        let _ = serde_json::to_writer(&mut *buf, &v);
    }
    match item {
        Item::Image {
            topic,
            header,
            pixels,
            log_ns,
        } => {
            let (stage, camera) = match topic {
                Topic::CaptureFrames => (Stage::Capture, "camera"),
                _ => (Stage::Warp, "robot_face"),
            };
            let stamp = match header.stages[stage.index()].done_ns {
                0 => header.capture_ns,
                t => t,
            };
            encode::raw_image(buf, &header, &pixels, clock.wall_of(stamp), camera);
            progress
                .queued_bytes
                .fetch_sub(pixels.len(), Ordering::Relaxed);
            (topic, log_ns, stamp)
        }
        Item::Control(c, log_ns) => {
            json(buf, encode::control(&c));
            (
                Topic::Controls,
                log_ns,
                c.stages[Stage::Regress.index()].done_ns,
            )
        }
        Item::Tick(t, log_ns) => {
            json(buf, encode::tick(&t));
            (Topic::Ticks, log_ns, t.t_ns)
        }
        Item::Arrival(a, log_ns) => {
            json(buf, encode::arrival(&a));
            (Topic::Arrivals, log_ns, a.t_ns)
        }
        Item::Truth(t, log_ns) => {
            json(buf, encode::truth(&t));
            (Topic::Truth, log_ns, 0)
        }
        Item::Telemetry(t, log_ns) => {
            let stage = Stage::ALL
                .iter()
                .copied()
                .find(|s| s.index() as u32 == t.stage)
                .unwrap_or(Stage::Capture);
            json(buf, encode::telemetry(&t));
            (Topic::Telemetry(stage), log_ns, t.published_ns)
        }
        Item::Actuator(t, log_ns) => {
            json(buf, encode::actuator(&t));
            (Topic::ActuatorTelemetry, log_ns, t.published_ns)
        }
        Item::Event(e, log_ns) => {
            json(buf, encode::event(&e, clock.wall_of(e.t_ns)));
            (Topic::Events, log_ns, e.t_ns)
        }
    }
}
